"""A reusable duck-typed Imu / MagneticField for ``EstimatorCore`` (numpy-free, ROS-free).

The replay's stream path and the live node's raw-CDR path decode messages into plain numbers
and hand them to the core through one ``MsgView`` each, refilled per message instead of
building a message object per sample.
"""


class _Stamp:
    __slots__ = ('sec', 'nanosec')


class _Header:
    __slots__ = ('stamp', 'frame_id')

    def __init__(self):
        self.stamp = _Stamp()


class _Vec:
    __slots__ = ('x', 'y', 'z')


class MsgView:
    """One reusable duck-typed Imu / MagneticField for ``EstimatorCore``.

    It carries every field the core reads (header, vectors, their covariances; not the
    input orientation) and is refilled for each message: the core copies what it keeps.
    """

    __slots__ = ('header', 'angular_velocity', 'linear_acceleration', 'magnetic_field',
                 'angular_velocity_covariance', 'linear_acceleration_covariance',
                 'magnetic_field_covariance')

    def __init__(self):
        """Make an empty view; fill its fields before each use."""
        self.header = _Header()
        self.angular_velocity = _Vec()
        self.linear_acceleration = _Vec()
        self.magnetic_field = _Vec()
