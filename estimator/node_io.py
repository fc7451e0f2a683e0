"""The live node's message path and executor, kept apart from the node's ROS interface.

- ``RawCodec``: Imu CDR bytes (a ``raw=True`` subscription) decoded into the fields of
  ``EstimatorCore.step_imu`` (``imu_sample``: the standard little-endian layout that
  ``cdr.decode_one`` reads, the layout of the last message remembered so that the next one of
  the same layout costs two struct calls) and MagneticField bytes into a reusable ``MsgView``,
  with rclpy's own deserialisation as the counted fallback for anything else and a counted
  drop for bytes nothing decodes; ``attitude/pose`` and ``imu/data`` built as CDR bytes (the
  pose from a template made by ``cdr.encode_stamped``, the output Imu from the input's bytes
  with orientation and its covariance written in).
- ``ObjectCodec``: the ``objects`` path's input: the same raw subscription, each message
  deserialised by rclpy into its message object inside a ``try`` (rclpy's own deserialisation
  in the executor would raise out of ``spin`` on bytes that do not decode), with the same
  counted drop for bytes nothing decodes.
- ``PublishGate``: output decimation (every n-th estimate, at most a rate in header-stamp
  time) while every sample is filtered; it also measures the publish rate.
- ``make_executor`` / ``spin``: the executor of ``main`` (``events``:
  ``rclpy.experimental.EventsExecutor``, or rclpy's ``single_threaded``).

rclpy is imported only inside the functions that need it.
"""

import math
import struct
import sys

from estimator import cdr
from estimator.msgview import MsgView
from estimator.settings import EXECUTORS

# How long one EventsExecutor spin call runs before the loop checks the context again (a
# shutdown also wakes the executor at once).
SPIN_PERIOD_S = 1.0

_N_IMU = 37  # float64 fields of an Imu after its header (cdr.FLAT_FIELDS)
_N_ORIENTATION = 13  # orientation (4) and orientation_covariance (9): what imu/data fills in
# The gyro, its covariance, the accelerometer and its covariance (the doubles after the 13).
_IMU_READINGS = struct.Struct(f'<{_N_IMU - _N_ORIENTATION}d')
_STAMP = struct.Struct('<iI')
_ZERO3 = bytes(24)  # a pose's position: x, y, z = 0.0


def _le_bytes_of(a):
    """Return ``f() -> the little-endian bytes of float64 array a`` (CDR's byte order)."""
    if sys.byteorder == 'little':
        return a.tobytes
    return lambda: a.byteswap().tobytes()


class RawCodec:
    """Decode Imu / MagneticField CDR bytes for the core; encode the node's outputs as bytes.

    :param world_frame_id: frame_id of the published pose.
    :param deserialize: ``f(bytes, msg_class) -> message`` for the layouts ``cdr.decode_one``
        does not read (rclpy's ``rclpy.serialization.deserialize_message``); it raises on
        bytes that do not decode.
    :param imu_class: the Imu message class given to ``deserialize``.
    :param mag_class: the MagneticField message class given to ``deserialize``.
    """

    def __init__(self, world_frame_id, deserialize, imu_class, mag_class):
        self._deserialize = deserialize
        self._imu_class = imu_class
        self._mag_class = mag_class
        self.imu_view = MsgView()
        self.mag_view = MsgView()
        # Counts of the messages decoded by the fallback and of those nothing decoded.
        self.counts = {'imu_fallback': 0, 'mag_fallback': 0, 'imu_undecodable': 0,
                       'mag_undecodable': 0}
        self.last_error = ''
        template = cdr.encode_stamped([0], str(world_frame_id), [[0.0] * 7], cdr.POSE)[0]
        head = template[12:len(template) - 7 * 8]  # frame_id's length, the frame_id, padding
        self._pose_head_pos = head + _ZERO3
        # The layout of the last Imu decoded: its length, where its doubles start and its
        # bytes from the frame_id's length to there (the same bytes and length: the same
        # layout, decoded without cdr.decode_one's checks).
        self._imu_n = -1
        self._imu_d = 0
        self._imu_head = b''
        self._q_bytes = self._cov_bytes = None

    def imu_sample(self, data):
        """Return the fields ``EstimatorCore.step_imu`` takes of Imu CDR bytes, or None.

        :param data: the CDR bytes of a ``sensor_msgs/Imu``.
        :returns: ``(stamp_ns, gyro, accel, gyro_cov, accel_cov)`` (tuples of floats) of the
            standard layout (exactly what ``cdr.decode_one`` decodes); None for any other
            (``imu`` then decodes it with rclpy, or counts it undecodable).
        """
        d = self._imu_d
        if len(data) == self._imu_n and data[12:d] == self._imu_head and data[:4] == cdr.CDR_LE:
            sec, nanosec = _STAMP.unpack_from(data, 4)
        else:
            got = cdr.decode_one(data, cdr.IMU)
            if got is None:
                return None
            sec, nanosec = got[0], got[1]
            self._imu_n = len(data)
            self._imu_d = d = len(data) - 8 * _N_IMU
            self._imu_head = data[12:d]
        v = _IMU_READINGS.unpack_from(data, d + 8 * _N_ORIENTATION)
        return sec * 1_000_000_000 + nanosec, v[0:3], v[12:15], v[3:12], v[15:24]

    def imu(self, data):
        """Return the Imu of CDR bytes for ``EstimatorCore.on_imu``, or None when undecodable.

        :param data: the CDR bytes of a ``sensor_msgs/Imu``.
        :returns: ``imu_view`` refilled (standard layout), an rclpy ``Imu`` (fallback,
            counted in ``imu_fallback``) or None (counted in ``imu_undecodable``, reason in
            ``last_error``).
        """
        v = self.imu_view
        vals = _decode_into(v, data, cdr.IMU)
        if vals is None:
            return self._fallback(data, self._imu_class, 'imu')
        g, a = v.angular_velocity, v.linear_acceleration
        g.x, g.y, g.z = vals[13], vals[14], vals[15]
        a.x, a.y, a.z = vals[25], vals[26], vals[27]
        v.angular_velocity_covariance = vals[16:25]
        v.linear_acceleration_covariance = vals[28:37]
        return v

    def deserialize_imu(self, data):
        """Return the rclpy ``Imu`` of CDR bytes (rclpy's deserialisation, no fast path).

        :param data: the CDR bytes of a ``sensor_msgs/Imu`` that ``imu`` decoded.
        """
        return self._deserialize(data, self._imu_class)

    def mag(self, data):
        """Return the MagneticField of CDR bytes for ``EstimatorCore.on_mag``, or None.

        :param data: the CDR bytes of a ``sensor_msgs/MagneticField``.
        :returns: ``mag_view`` refilled, an rclpy ``MagneticField`` (fallback) or None; see
            ``imu``.
        """
        v = self.mag_view
        vals = _decode_into(v, data, cdr.MAG)
        if vals is None:
            return self._fallback(data, self._mag_class, 'mag')
        m = v.magnetic_field
        m.x, m.y, m.z = vals[0], vals[1], vals[2]
        v.magnetic_field_covariance = vals[3:12]
        return v

    def _fallback(self, data, msg_class, kind):
        msg = _deserialize_counted(self, data, msg_class, kind)
        if msg is not None:
            self.counts[f'{kind}_fallback'] += 1
        return msg

    def bind_estimate(self, q, cov):
        """Set the arrays ``pose_of`` and ``imu_of`` read (views refilled per estimate).

        :param q: the orientation x, y, z, w, (4,) float64 array
            (``EstimatorCore.orientation_view``).
        :param cov: its covariance, row-major (9,) float64 array, rad^2
            (``EstimatorCore.orientation_covariance_view``).
        """
        self._q_bytes = _le_bytes_of(q)
        self._cov_bytes = _le_bytes_of(cov)

    def pose_of(self, data):
        """Return the ``attitude/pose`` CDR bytes of an Imu that ``imu_sample`` read.

        The orientation is the one of the arrays of ``bind_estimate``.

        :param data: the input's CDR bytes (its stamp is copied as it is).
        """
        return b''.join((cdr.CDR_LE, data[4:12], self._pose_head_pos, self._q_bytes()))

    def imu_of(self, data):
        """Return the ``imu/data`` CDR bytes of the Imu that ``imu_sample`` read last.

        The orientation and its covariance are the ones of the arrays of ``bind_estimate``.

        :param data: the input's CDR bytes.
        """
        d = self._imu_d
        return b''.join((data[:d], self._q_bytes(), self._cov_bytes(),
                         data[d + 8 * _N_ORIENTATION:]))


def _deserialize_counted(codec, data, msg_class, kind):
    """Return ``codec._deserialize(data, msg_class)``, or None counted as undecodable.

    :param codec: a ``RawCodec`` or ``ObjectCodec`` (its ``counts`` and ``last_error``).
    :param kind: ``imu`` or ``mag`` (the count ``<kind>_undecodable``).
    """
    try:
        return codec._deserialize(bytes(data), msg_class)
    except Exception as err:  # noqa: B902 - rclpy raises RMWError (and others) on garbage
        codec.counts[f'{kind}_undecodable'] += 1
        codec.last_error = f'{len(data)} bytes: {" ".join(str(err).split())[:200]}'
        return None


class ObjectCodec:
    """The ``objects`` path's input: rclpy message objects of CDR bytes, never raising.

    :param deserialize: ``f(bytes, msg_class) -> message`` (rclpy's
        ``rclpy.serialization.deserialize_message``); it raises on bytes that do not decode.
    :param imu_class: the Imu message class.
    :param mag_class: the MagneticField message class.
    """

    def __init__(self, deserialize, imu_class, mag_class):
        self._deserialize = deserialize
        self._imu_class = imu_class
        self._mag_class = mag_class
        # Counts of the messages nothing decoded (dropped).
        self.counts = {'imu_undecodable': 0, 'mag_undecodable': 0}
        self.last_error = ''

    def imu(self, data):
        """Return the rclpy ``Imu`` of CDR bytes, or None (``imu_undecodable`` counted).

        :param data: the CDR bytes of a ``sensor_msgs/Imu``.
        """
        return _deserialize_counted(self, data, self._imu_class, 'imu')

    def mag(self, data):
        """Return the rclpy ``MagneticField`` of CDR bytes, or None (``mag_undecodable``).

        :param data: the CDR bytes of a ``sensor_msgs/MagneticField``.
        """
        return _deserialize_counted(self, data, self._mag_class, 'mag')


def _decode_into(view, data, msgtype):
    """Decode ``data`` with ``cdr.decode_one``: fill ``view``'s header, return the values.

    :returns: the values after the header (tuple), or None when the layout is not the standard
        one (the view is then untouched).
    """
    got = cdr.decode_one(data, msgtype)
    if got is None:
        return None
    st = view.header.stamp
    st.sec, st.nanosec, view.header.frame_id, vals = got
    return vals


class PublishGate:
    """Decide which estimates are published; every one is filtered all the same.

    An estimate is published when at least ``every_n`` estimates were made since the last
    published one (it included) and, with ``max_rate`` > 0, its header stamp is at least
    ``1 / max_rate`` s after the last published stamp. A stamp before the last published one
    (the filter restarted after a jump back in time) is published and restarts the count.
    The settings are read at each call, so a parameter change applies from the next estimate.
    """

    def __init__(self):
        """Start with nothing published."""
        self._since = 0
        self._last_ns = None
        self.published = 0
        self.estimates = 0
        self._mark = (None, 0)

    def due(self, stamp_ns, every_n, max_rate):
        """Count one estimate; return True when it is to be published.

        :param stamp_ns: its header stamp, int ns.
        :param every_n: publish every n-th estimate, int >= 1.
        :param max_rate: at most this many per second of header-stamp time, Hz; 0 = no limit.
        """
        self.estimates += 1
        self._since += 1
        last = self._last_ns
        if last is None or stamp_ns < last:
            ok = True
        else:
            ok = self._since >= every_n and (
                max_rate <= 0.0 or (stamp_ns - last) * max_rate >= 1e9 * (1.0 - 1e-9))
        if ok:
            self._since = 0
            self._last_ns = stamp_ns
            self.published += 1
        return ok

    def rate(self, now_ns):
        """Return the estimates published per second since the previous call; mark ``now_ns``.

        :param now_ns: the time of this call (the node clock), int ns.
        :returns: the publish rate in Hz; NaN on the first call.
        """
        t0, n0 = self._mark
        self._mark = (now_ns, self.published)
        if t0 is None or now_ns <= t0:
            return math.nan
        return (self.published - n0) * 1e9 / (now_ns - t0)


class Listened:
    """Tell whether a publisher has a matched subscription, at no cost while it has one.

    The node skips serialising and writing an output nobody subscribes to (on a small
    computer the unread ``imu/data`` of a vehicle that only uses the pose is a few percent of
    a core at 1 kHz). The publisher's matched events (``PublisherEventCallbacks(matched=
    self.on_matched)``) keep ``count``; while it is 0 each ``any`` call asks the publisher
    itself (about 1 us), so that a subscriber matched before its event was taken (both come
    through the executor) still gets every estimate from its match on.
    """

    def __init__(self):
        """Start with no subscription known."""
        self.count = 0
        self.publisher = None

    def on_matched(self, info):
        """Take a matched event: ``info.current_count`` subscriptions now match."""
        self.count = int(info.current_count)

    def any(self):
        """Return True when the publisher (set in ``publisher``) has a matched subscription."""
        if self.count > 0:
            return True
        return self.publisher.get_subscription_count() > 0


def reliability_policy(name):
    """Return rclpy's ``ReliabilityPolicy`` of a reliability setting's value.

    :param name: ``reliable`` or ``best_effort`` (``settings.QOS_RELIABILITIES``).
    :raises ValueError: on another name.
    """
    from rclpy.qos import ReliabilityPolicy

    if name == 'reliable':
        return ReliabilityPolicy.RELIABLE
    if name == 'best_effort':
        return ReliabilityPolicy.BEST_EFFORT
    raise ValueError(f'reliability must be reliable or best_effort, got {name!r}')


def make_executor(name, context=None):
    """Return a new executor of ``name`` (one of ``EXECUTORS``).

    :param name: ``events`` (``rclpy.experimental.EventsExecutor``) or ``single_threaded``.
    :param context: the rclpy context, or None for the default one.
    :raises ValueError: on another name.
    """
    if name == 'events':
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if name == 'single_threaded':
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor must be one of {", ".join(EXECUTORS)}, got {name!r}')


def spin(node, executor):
    """Run ``node``'s callbacks on ``executor`` until its context shuts down.

    The EventsExecutor is spun in calls of ``SPIN_PERIOD_S`` with a deadline
    (``spin_until_future_complete`` of a future that never completes): in the Jazzy wheel its
    ``spin()`` and ``spin_once()`` without a timeout busy-wait and deliver no timer and at most
    one subscription callback (see README "Live node"), while the calls with a deadline work.
    Other executors are spun as ``rclpy.spin`` does.

    :param node: the rclpy node.
    :param executor: from ``make_executor``.
    :raises rclpy.executors.ExternalShutdownException: when the context shuts down while
        spinning (SIGINT, SIGTERM), as ``rclpy.spin`` does.
    """
    from rclpy.executors import Executor
    from rclpy.task import Future

    executor.add_node(node)
    try:
        if not isinstance(executor, Executor):  # the EventsExecutor (a C++ class)
            never = Future()
            while executor.context.ok():
                executor.spin_until_future_complete(never, timeout_sec=SPIN_PERIOD_S)
        else:
            while executor.context.ok():
                executor.spin_once()
    finally:
        executor.remove_node(node)
