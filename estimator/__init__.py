"""Quaternion indirect Kalman filter for AUV attitude, with a ROS 2 node and a replay tool."""

__version__ = '0.1.0'
