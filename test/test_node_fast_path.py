"""The live node's per-message fast path equals the general one it short-cuts.

``RawCodec.imu_sample`` remembers the layout of the last Imu it decoded and reads the next one
of the same bytes-before-the-doubles with two struct calls: it must accept exactly what
``cdr.decode_one`` accepts and give the same numbers, whatever the order of layouts.
``EstimatorCore.step_imu`` (no ``ImuEstimate`` built) must leave the core exactly as
``on_imu`` does: the same estimate, counters and log lines, also for messages the rules count.
"""

import time

import numpy as np
import pytest

from estimator import bag, cdr
from estimator.core import EstimatorCore
from estimator.node_io import RawCodec

T0 = 1_700_000_000_000_000_000


def _no_rclpy(data, msg_class):
    raise ValueError('rclpy is not used for the standard layout')


def _raw(stamp_ns, frame_id, rng, gyro_cov0=1e-4, accel_cov0=1e-2):
    gyro_cov = np.diag([1e-4, 2e-4, 3e-4]).ravel()
    accel_cov = np.diag([1e-2, 2e-2, 3e-2]).ravel()
    gyro_cov[0], accel_cov[0] = gyro_cov0, accel_cov0
    return bag.serialize(bag.imu_msg(stamp_ns, frame_id, rng.normal(size=3) * 0.1,
                                     [0.1, -0.2, 9.8] + rng.normal(size=3) * 0.01,
                                     gyro_cov=gyro_cov, accel_cov=accel_cov))


def _variants(raw):
    """Return bytes of other layouts made from ``raw``: each one cdr.decode_one refuses."""
    n_frame = int.from_bytes(raw[12:16], 'little')
    bad_utf8 = bytearray(raw)
    bad_utf8[16] = 0xff
    no_nul = bytearray(raw)
    no_nul[15 + n_frame] = ord('x')
    return [raw[:-8], raw + b'\x00', b'\x00\x00' + raw[2:], bytes(bad_utf8), bytes(no_nul)]


def test_imu_sample_accepts_and_reads_exactly_what_decode_one_does():
    codec = RawCodec('odom', _no_rclpy, None, None)
    rng = np.random.default_rng(4)
    frames = ['imu', 'imu', 'imu_link', '', 'caf\u00e9', 'imu', 'a' * 7, 'a' * 8]
    seen = 0
    for k in range(80):
        raw = _raw(T0 + k * 1_000_123, frames[k % len(frames)], rng)
        # Other layouts between standard ones: the remembered layout must not leak.
        for data in [raw] + (_variants(raw) if k % 3 == 0 else []) + [raw]:
            got, want = codec.imu_sample(data), cdr.decode_one(data, cdr.IMU)
            assert (got is None) == (want is None), (k, data)
            if want is None:
                continue
            sec, nanosec, _, vals = want
            assert got == (sec * 1_000_000_000 + nanosec, vals[13:16], vals[25:28],
                           vals[16:25], vals[28:37])
            seen += 1
    assert seen == 160


def _stream(rng):
    """Yield Imu CDR bytes at 100 Hz with the cases the rules count now and then."""
    t = T0
    for k in range(300):
        t += 10_000_000
        if k == 50:
            yield _raw(t, 'imu', rng)  # then the same stamp again: a duplicate
        if k == 80:
            yield _raw(t - 15_000_000, 'imu', rng)  # older than the last: out of order
        if k == 120:
            t += 300_000_000  # a gap the rules bridge or re-initialise from
        if k == 200:
            yield _raw(t, 'imu', rng, gyro_cov0=-1.0)  # no gyro: rejected
            t += 10_000_000
        yield _raw(t, 'imu', rng, accel_cov0=-1.0 if k % 37 == 0 else 1e-2)


def test_step_imu_leaves_the_core_as_on_imu_does():
    codec = RawCodec('odom', _no_rclpy, None, None)
    a, b = EstimatorCore(), EstimatorCore()
    rng = np.random.default_rng(5)
    estimates, lines = 0, []
    for j, raw in enumerate(_stream(rng)):
        now = T0 + j * 1_000_000_000  # one throttle period apart: every reason logs
        ea = a.on_imu(bag.deserialize(raw, cdr.IMU), now_ns=now)
        ok = b.step_imu(*codec.imu_sample(raw), now_ns=now)
        assert ok == (ea is not None), j
        if ok:
            estimates += 1
            np.testing.assert_array_equal(b.orientation_view, ea.orientation)
            np.testing.assert_array_equal(b.orientation_covariance_view,
                                          ea.orientation_covariance)
        log = a.pop_log()
        assert log == b.pop_log(), j
        lines += [text for _, _, text in log]
    assert a.counters == b.counters
    for reason in ('imu_duplicate_stamp', 'imu_out_of_order', 'imu_no_gyro',
                   'accel_not_provided'):
        assert a.counters.get(reason, 0) >= 1, (reason, a.counters)
    assert any('s older)' in text for text in lines), lines  # the details are compared too
    assert estimates == a.imu_count == b.imu_count > 250
    assert a.diagnostic_status(T0).values == b.diagnostic_status(T0).values


@pytest.mark.ros
def test_raw_publish_keeps_the_publisher_handle_guard():
    """The raw path's publish holds the publisher's handle as ``Publisher.publish`` does.

    Without the guard a node destroyed while another thread (an executor's) is inside the
    publish frees the publisher under it; with it the destruction waits, and a publish after
    it raises ``InvalidHandle`` instead.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.exceptions import InvalidHandle

    from estimator.node import node_class

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = node_class()(context=ctx, namespace='/fast_path_guard')
        rng = np.random.default_rng(20)
        published = []
        handle = node._pose_handle
        try:
            # A subscriber: an output nobody subscribes to is not written at all.
            node.create_subscription(PoseStamped, 'attitude/pose', lambda m: None, 10)
            deadline = time.monotonic() + 30.0
            while node._pose_pub.get_subscription_count() == 0:
                assert time.monotonic() < deadline, 'the subscription never matched'
                time.sleep(0.01)
            node._pose_handle = _Recording(handle, published)
            for i in range(3):
                node._on_imu_raw(_raw(T0 + i * 10_000_000, 'imu', rng))
            assert len(published) == 3 and all(published), published  # held while publishing
            node._pose_handle = handle
        finally:
            node.destroy_node()
        with pytest.raises(InvalidHandle):
            node._on_imu_raw(_raw(T0 + 40_000_000, 'imu', rng))
    finally:
        rclpy.try_shutdown(context=ctx)


class _Recording:
    """A publisher handle that records whether it was entered when ``publish_raw`` ran."""

    def __init__(self, handle, out):
        self._handle, self._out, self._held = handle, out, False

    def __enter__(self):
        self._handle.__enter__()
        self._held = True
        return self

    def __exit__(self, *exc):
        self._held = False
        return self._handle.__exit__(*exc)

    def publish_raw(self, data):
        self._out.append(self._held)
        self._handle.publish_raw(data)
