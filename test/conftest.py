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


def write_bag_slice(source, out, seconds, topics=('/imu/data_raw', '/imu/mag',
                                                  '/ground_truth/pose')):
    """Write the first ``seconds`` of a bag's ``topics`` (metadata kept) as a bag; return it.

    :param source: the bag folder to read.
    :param out: the bag folder to write (must not exist).
    :param seconds: how much of the bag, from its first message, in s.
    """
    from estimator import bag as bagio

    info = bagio.bag_info(source)
    with bagio.open_reader(source) as reader, \
            bagio.BagWriter(out, custom_data=info.get('custom_data') or None) as w:
        conns = [c for c in reader.connections if c.topic in topics]
        for c in conns:
            w.add_topic(c.topic, c.msgtype)
        t0 = None
        for conn, t, raw in reader.messages(connections=conns):
            t0 = t if t0 is None else t0
            if t - t0 > seconds * 1e9:
                break
            w.write(conn.topic, t, bytes(raw))
    return out
