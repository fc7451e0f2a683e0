"""The ROS 2 node ``attitude_estimator`` (placeholder until the node issue lands)."""

import argparse
import sys


def main(argv=None):
    """Run the node; ``--help`` prints usage without starting ROS."""
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog='attitude_estimator',
        description='Quaternion indirect Kalman filter attitude estimator (ROS 2 node).')
    parser.parse_known_args(argv)
    return 0


if __name__ == '__main__':
    sys.exit(main())
