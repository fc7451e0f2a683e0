"""Play a bag's IMU, magnetometer (and ground-truth) topics into ROS 2 with rclpy publishers.

A small stand-in for ``ros2 bag play``: messages are read with rosbags
(:func:`estimator.bag.iter_messages`, log-time order), converted field by field to the rclpy
classes (header stamps unchanged) and published at the recorded rate times ``speed``, or as
fast as possible with ``speed <= 0``. Between messages the given executor is spun, so a node
that plays and subscribes in one thread keeps receiving.

Command line: ``python -m estimator.player --bag bags/auv_waves [--speed 1.0]
[--ground-truth] [--reliable]`` (needs ``ROS_DOMAIN_ID``; loopback is enforced).
"""

import argparse
import os
import sys
import time

from estimator.bag import IMU, iter_messages, MAG, POSE

IMU_TOPIC = '/imu/data_raw'
MAG_TOPIC = '/imu/mag'
GROUND_TRUTH_TOPIC = '/ground_truth/pose'
TYPES = {IMU_TOPIC: IMU, MAG_TOPIC: MAG, GROUND_TRUTH_TOPIC: POSE}


def _copy_header(dst, src):
    dst.stamp.sec = int(src.stamp.sec)
    dst.stamp.nanosec = int(src.stamp.nanosec)
    dst.frame_id = str(src.frame_id)


def _copy_vector3(dst, src):
    dst.x, dst.y, dst.z = float(src.x), float(src.y), float(src.z)


def _copy_quaternion(dst, src):
    dst.x, dst.y, dst.z, dst.w = float(src.x), float(src.y), float(src.z), float(src.w)


def _cov(values):
    return [float(v) for v in values]


def to_rclpy(msgtype, msg):
    """Return the rclpy message equal to the rosbags message ``msg`` of type ``msgtype``.

    :param msgtype: ``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/MagneticField`` or
        ``geometry_msgs/msg/PoseStamped``.
    :param msg: a rosbags (or any duck-typed) message with the same field names.
    :raises ValueError: for another message type.
    """
    if msgtype == IMU:
        from sensor_msgs.msg import Imu
        out = Imu()
        _copy_header(out.header, msg.header)
        _copy_quaternion(out.orientation, msg.orientation)
        out.orientation_covariance = _cov(msg.orientation_covariance)
        _copy_vector3(out.angular_velocity, msg.angular_velocity)
        out.angular_velocity_covariance = _cov(msg.angular_velocity_covariance)
        _copy_vector3(out.linear_acceleration, msg.linear_acceleration)
        out.linear_acceleration_covariance = _cov(msg.linear_acceleration_covariance)
        return out
    if msgtype == MAG:
        from sensor_msgs.msg import MagneticField
        out = MagneticField()
        _copy_header(out.header, msg.header)
        _copy_vector3(out.magnetic_field, msg.magnetic_field)
        out.magnetic_field_covariance = _cov(msg.magnetic_field_covariance)
        return out
    if msgtype == POSE:
        from geometry_msgs.msg import PoseStamped
        out = PoseStamped()
        _copy_header(out.header, msg.header)
        _copy_vector3(out.pose.position, msg.pose.position)
        _copy_quaternion(out.pose.orientation, msg.pose.orientation)
        return out
    raise ValueError(f'cannot convert message type {msgtype!r}')


def rclpy_class(msgtype):
    """Return the rclpy message class of ``msgtype`` (one of the three played types)."""
    if msgtype == IMU:
        from sensor_msgs.msg import Imu
        return Imu
    if msgtype == MAG:
        from sensor_msgs.msg import MagneticField
        return MagneticField
    if msgtype == POSE:
        from geometry_msgs.msg import PoseStamped
        return PoseStamped
    raise ValueError(f'no rclpy class for {msgtype!r}')


def load_messages(bag, topics=(IMU_TOPIC, MAG_TOPIC), start_s=None, duration_s=None):
    """Read ``topics`` of ``bag`` as rclpy messages, in log-time order.

    :param bag: the bag folder.
    :param topics: topic names (of the types in ``TYPES``); all must be in the bag.
    :param start_s: skip messages logged earlier than this many s after the first, or None.
    :param duration_s: stop after this many s of bag time from the start, or None.
    :returns: list of ``(topic, log_time_ns, rclpy message)``.
    """
    out = []
    t0 = None
    for topic, t, msg in iter_messages(bag, topics):
        if t0 is None:
            t0 = t
        rel = (t - t0) * 1e-9
        if start_s is not None and rel < start_s:
            continue
        if duration_s is not None and rel > (start_s or 0.0) + duration_s:
            break
        out.append((topic, t, to_rclpy(TYPES[topic], msg)))
    return out


class BagPlayer:
    """Publish recorded messages from a node, paced by their log times.

    :param node: the rclpy node that owns the publishers.
    :param messages: ``(topic, log_time_ns, rclpy message)`` in log-time order (see
        ``load_messages``).
    :param qos: a ``QoSProfile`` or depth for every publisher (default: reliable, depth 100).
    """

    def __init__(self, node, messages, qos=100):
        self.node = node
        self.messages = list(messages)
        self.publishers = {}
        for topic, _, msg in self.messages:
            if topic not in self.publishers:
                self.publishers[topic] = node.create_publisher(type(msg), topic, qos)
        self.sent = {topic: 0 for topic in self.publishers}

    def wait_for_subscribers(self, executor, topics=None, timeout_s=15.0):
        """Spin ``executor`` until each of ``topics`` has a subscriber; return True if so.

        :param topics: topic names (default: the IMU topic when played, else all).
        :param timeout_s: give up after this long, s.
        """
        if topics is None:
            topics = [IMU_TOPIC] if IMU_TOPIC in self.publishers else list(self.publishers)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(self.publishers[t].get_subscription_count() > 0 for t in topics):
                return True
            executor.spin_once(timeout_sec=0.05)
        return False

    def play(self, executor, speed=1.0, on_message=None, should_stop=None, wait_for=None,
             wait_timeout_s=2.0):
        """Publish every message, spinning ``executor`` in between; return the count sent.

        :param executor: an rclpy executor holding the nodes to keep serving.
        :param speed: playback rate factor (2.0 = twice real time); ``<= 0``: as fast as
            possible (the executor still gets one non-blocking turn per message).
        :param on_message: called as ``on_message(index, topic, log_time_ns)`` right after
            each publish (before the lock-step wait), or None.
        :param should_stop: called before each message; playback stops when it returns true.
        :param wait_for: lock step: after each IMU message, spin until ``wait_for()`` is true
            (e.g. its estimate arrived) or ``wait_timeout_s`` passed; None: no waiting.
        """
        if not self.messages:
            return 0
        t0 = self.messages[0][1]
        wall0 = time.monotonic()
        count = 0
        for i, (topic, t, msg) in enumerate(self.messages):
            if should_stop is not None and should_stop():
                break
            if speed > 0:
                target = wall0 + (t - t0) * 1e-9 / speed
                while True:
                    left = target - time.monotonic()
                    if left <= 0:
                        break
                    executor.spin_once(timeout_sec=min(left, 0.05))
            else:
                executor.spin_once(timeout_sec=0.0)
            self.publishers[topic].publish(msg)
            self.sent[topic] += 1
            count += 1
            # on_message first: a lock-step wait_for may count what on_message counts.
            if on_message is not None:
                on_message(i, topic, t)
            if wait_for is not None and topic == IMU_TOPIC:
                deadline = time.monotonic() + wait_timeout_s
                while not wait_for() and time.monotonic() < deadline:
                    executor.spin_once(timeout_sec=0.01)
        return count


def main(argv=None):
    """Play a bag from the command line; return the exit code."""
    parser = argparse.ArgumentParser(prog='python -m estimator.player', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--bag', required=True, help='bag folder')
    parser.add_argument('--speed', type=float, default=1.0,
                        help='rate factor; <= 0: as fast as possible (default 1.0)')
    parser.add_argument('--ground-truth', action='store_true',
                        help=f'also publish {GROUND_TRUTH_TOPIC}')
    args = parser.parse_args(argv)

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if 'ROS_DOMAIN_ID' not in os.environ:
        print('player: set ROS_DOMAIN_ID (DDS stays on loopback)', file=sys.stderr)
        return 2
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    topics = [IMU_TOPIC, MAG_TOPIC] + ([GROUND_TRUTH_TOPIC] if args.ground_truth else [])
    messages = load_messages(args.bag, topics)
    rclpy.init()
    node = rclpy.create_node('bag_player')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        player = BagPlayer(node, messages)
        player.wait_for_subscribers(executor, timeout_s=5.0)
        n = player.play(executor, speed=args.speed)
        print(f'player: published {n} messages ({player.sent})')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
