"""Shared pytest set-up: keep DDS on loopback with a domain id of the test suite's own."""

import os
from pathlib import Path

# Set before anything imports rclpy, so that even a bare `pytest` never leaves loopback.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '59')

REPO_ROOT = Path(__file__).resolve().parents[1]
BAGS_DIR = REPO_ROOT / 'bags'
CONFIG_DIR = REPO_ROOT / 'config'
BROAD_DIR = REPO_ROOT.parent / 'shared' / 'data' / 'broad'
