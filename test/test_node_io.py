"""The live node's message path without a node: raw CDR decoding and encoding, decimation.

``cdr.decode_one`` must accept exactly what ``bag.decode_stamped`` reads without its fallback
and decode it to the same numbers; ``RawCodec`` must hand the core what rclpy's own
deserialisation would, build output bytes equal to rosbags' serialisation of the same
messages, and count (never raise on) bytes that nothing decodes. The executor helper is run
in-process on a context of its own.
"""

import os
import threading
import time

import numpy as np
import pytest

from conftest import BAGS_DIR
from estimator import bag
from estimator import cdr
from estimator.core import EstimatorCore
from estimator.node_io import make_executor, PublishGate, RawCodec

TYPES = (bag.IMU, bag.MAG, bag.POSE)


def _first_raws(path, n):
    out = {t: [] for t in TYPES}
    with bag.open_reader(path) as reader:
        for conn, _, raw in reader.messages():
            if conn.msgtype in out and len(out[conn.msgtype]) < n:
                out[conn.msgtype].append(bytes(raw))
    return out


def _same(one, bulk, i):
    st, ids, vals, _ = bulk
    sec, nanosec, frame_id, values = one
    assert sec * 1_000_000_000 + nanosec == st[i]
    assert frame_id == ids[i]
    np.testing.assert_array_equal(np.array(values).view(np.uint64), vals[i].view(np.uint64))


def test_decode_one_equals_decode_stamped_on_bundled_messages():
    raws = _first_raws(BAGS_DIR / 'auv_waves', 600)
    for msgtype, rs in raws.items():
        if not rs:
            continue
        bulk = bag.decode_stamped(rs, msgtype)
        assert bulk[3] == 0
        for i, raw in enumerate(rs):
            _same(cdr.decode_one(raw, msgtype), bulk, i)


@pytest.mark.parametrize('msgtype', TYPES)
def test_decode_one_accepts_exactly_what_the_bulk_decoder_reads(msgtype):
    """Mutated bytes: decode_one returns None exactly where decode_stamped falls back."""
    rng = np.random.default_rng(5)
    base = [bag.serialize(m) for m in (
        bag.imu_msg(10**18 + 7, fid, [0.1, 0.2, 0.3], [0.0, 0.0, 9.8]) if msgtype == bag.IMU
        else bag.mag_msg(10**18 + 7, fid, [2e-5, 0.0, -4e-5]) if msgtype == bag.MAG
        else bag.pose_msg(10**18 + 7, fid, [0.0, 0.0, 0.0, 1.0])
        for fid in ('', 'a', 'imu_link', 'caf\u00e9', 'x' * 13))]
    cases = list(base)
    for raw in base:
        cases.append(raw + b'\x00' * 8)
        cases.append(raw[:-8])
        cases.append(b'\x01\x00\x00\x00' + raw[4:])  # big-endian marker
        for _ in range(40):
            b = bytearray(raw)
            pos = int(rng.integers(0, min(len(b), 40)))
            b[pos] = int(rng.integers(0, 256))
            cases.append(bytes(b))
    calls = []

    def fallback(raw, _):
        calls.append(raw)
        return bag.deserialize(base[2], msgtype)
    n_read = 0
    for raw in cases:
        calls.clear()
        bulk = bag.decode_stamped([raw], msgtype, deserialize=fallback)
        one = cdr.decode_one(raw, msgtype)
        if one is None:
            assert bulk[3] == 1 and calls == [raw], raw
        else:
            assert bulk[3] == 0, raw
            _same(one, bulk, 0)
            n_read += 1
    assert len(base) <= n_read < len(cases)


def _deserialize():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, MagneticField

    return deserialize_message, Imu, MagneticField


def _codec(world='odom'):
    deserialize, imu_cls, mag_cls = _deserialize()
    return RawCodec(world, deserialize, imu_cls, mag_cls)


def _imu(stamp_ns, frame_id='imu_link', rng=None):
    rng = rng or np.random.default_rng(1)
    return bag.imu_msg(stamp_ns, frame_id, rng.normal(size=3) * 0.1,
                       [0.1, -0.2, 9.8] + rng.normal(size=3) * 0.01,
                       gyro_cov=np.diag([1e-4, 2e-4, 3e-4]).ravel(),
                       accel_cov=np.diag([1e-2, 2e-2, 3e-2]).ravel())


def test_raw_codec_feeds_the_core_what_rclpy_messages_give():
    deserialize, imu_cls, mag_cls = _deserialize()
    codec = _codec()
    a, b = EstimatorCore(), EstimatorCore()
    rng = np.random.default_rng(2)
    t0 = 1_700_000_000_000_000_000
    for k in range(60):
        t = t0 + k * 10_000_000
        if k % 5 == 0:
            mraw = bag.serialize(bag.mag_msg(t - 1000, 'imu_link', [2.2e-5, 0.3e-5, -4.1e-5],
                                             np.diag([1e-12] * 3).ravel()))
            a.on_mag(codec.mag(mraw))
            b.on_mag(deserialize(mraw, mag_cls))
        raw = bag.serialize(_imu(t, rng=rng))
        view = codec.imu(raw)
        assert view is codec.imu_view
        ea, eb = a.on_imu(view), b.on_imu(deserialize(raw, imu_cls))
        assert (ea is None) == (eb is None)
        if ea is not None:
            assert ea.stamp_ns == eb.stamp_ns and ea.frame_id == eb.frame_id
            for name in ('orientation', 'orientation_covariance', 'angular_velocity',
                         'angular_velocity_covariance', 'linear_acceleration',
                         'linear_acceleration_covariance'):
                np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name), name)
    assert a.imu_count == b.imu_count == 60
    assert a.counters == b.counters
    assert codec.counts == dict.fromkeys(codec.counts, 0)


@pytest.mark.parametrize('world', ['', 'odom', 'world_ned', 'caf\u00e9'])
def test_output_bytes_equal_rosbags_serialisation(world):
    codec = _codec(world)
    core = EstimatorCore()
    rng = np.random.default_rng(3)
    for k, stamp in enumerate((1_700_000_000_000_000_000, 1_700_000_000_010_000_001,
                               1_700_000_001_020_000_002)):
        msg = _imu(stamp, 'imu' if k else 'an_imu_frame', rng)
        raw = bag.serialize(msg)
        assert core.step_imu(*codec.imu_sample(raw))
        q, cov = core.orientation_view, core.orientation_covariance_view
        codec.bind_estimate(q, cov)
        assert codec.pose_of(raw) == bag.serialize(bag.pose_msg(stamp, world, q))
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (
            float(c) for c in q)
        msg.orientation_covariance = np.array(cov, dtype=float)
        assert codec.imu_of(raw) == bag.serialize(msg)


def test_unusual_layouts_fall_back_to_rclpy_and_are_counted():
    codec = _codec()
    msg = _imu(1_700_000_000_000_000_000)
    big = bytes(bag.TYPESTORE.serialize_cdr(msg, bag.IMU, little_endian=False))
    got = codec.imu(big)
    assert got is not codec.imu_view and type(got).__name__ == 'Imu'
    assert got.angular_velocity.x == msg.angular_velocity.x
    assert got.header.stamp.sec == msg.header.stamp.sec
    # A trailing byte: the length does not add up, rclpy reads it all the same.
    assert codec.imu(bag.serialize(msg) + b'\x00') is not None
    mag = bytes(bag.TYPESTORE.serialize_cdr(bag.mag_msg(5, 'm', [1e-5, 0.0, 0.0]), bag.MAG,
                                            little_endian=False))
    assert codec.mag(mag).magnetic_field.x == 1e-5
    assert codec.counts == {'imu_fallback': 2, 'mag_fallback': 1, 'imu_undecodable': 0,
                            'mag_undecodable': 0}


def test_garbage_is_counted_never_raised():
    codec = _codec()
    rng = np.random.default_rng(4)
    good = bag.serialize(_imu(1_700_000_000_000_000_000))
    garbage = [b'', b'\x00', good[:30], good[:-9], os.urandom(324), os.urandom(7),
               b'\x00\x01\x00\x00' + os.urandom(320)]
    garbage += [bytes(rng.integers(0, 256, size=int(n), dtype=np.uint8))
                for n in rng.integers(0, 600, size=50)]
    n_none = 0
    for raw in garbage:
        for decode in (codec.imu, codec.mag):
            n_none += decode(raw) is None
    c = codec.counts
    assert c['imu_undecodable'] + c['mag_undecodable'] == n_none >= 14
    assert c['imu_undecodable'] + c['mag_undecodable'] + c['imu_fallback'] + \
        c['mag_fallback'] == 2 * len(garbage)
    assert 'bytes' in codec.last_error
    assert codec.imu(good) is codec.imu_view  # and the codec still works


def test_publish_gate_every_n_and_max_rate():
    gate = PublishGate()
    stamps = [10**18 + k * 1_000_000 for k in range(12)]  # 1 kHz
    assert [gate.due(t, 3, 0.0) for t in stamps] == [True, False, False] * 4
    assert (gate.published, gate.estimates) == (4, 12)
    gate = PublishGate()
    # At most 250 Hz of 1 kHz: every 4th, the 4 ms boundary included.
    assert [k for k, t in enumerate(stamps) if gate.due(t, 1, 250.0)] == [0, 4, 8]
    # Both limits: the stricter wins.
    gate = PublishGate()
    assert [k for k, t in enumerate(stamps) if gate.due(t, 5, 250.0)] == [0, 5, 10]
    # A stamp back in time (restart) is published and restarts the count.
    gate = PublishGate()
    assert [gate.due(t, 3, 0.0) for t in (100, 200, 300, 400, 50, 60, 70, 80)] == \
        [True, False, False, True, True, False, False, True]
    # Defaults: every estimate.
    gate = PublishGate()
    assert all(gate.due(t, 1, 0.0) for t in stamps)


def test_publish_gate_rate():
    gate = PublishGate()
    assert np.isnan(gate.rate(0))
    for k in range(50):
        gate.due(10**18 + k * 1_000_000, 2, 0.0)
    assert gate.rate(500_000_000) == pytest.approx(50.0)  # 25 published in 0.5 s
    assert gate.rate(1_500_000_000) == 0.0


def test_make_executor_rejects_unknown_names():
    with pytest.raises(ValueError, match='events, single_threaded'):
        make_executor('multi')


@pytest.mark.parametrize('name', ['events', 'single_threaded'])
def test_spin_runs_subscriptions_timers_and_services_until_shutdown(name):
    """Both executors through ``node_io.spin``: every kind of callback, then a clean stop."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from estimator.node_io import spin

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '59')),
               signal_handler_options=SignalHandlerOptions.NO)
    ns = f'/node_io_test_{os.getpid()}_{name}'
    node = rclpy.create_node('spun', namespace=ns, context=ctx)
    other = rclpy.create_node('feeder', namespace=ns, context=ctx)
    got, ticks, served = [], [], []
    node.create_subscription(String, 'chatter', got.append, 10)
    node.create_timer(0.05, lambda: ticks.append(1))
    node.create_service(Trigger, 'poke', lambda req, res: served.append(1) or res)
    pub = other.create_publisher(String, 'chatter', 10)
    client = other.create_client(Trigger, 'poke')
    errors = []

    def feed():
        try:
            deadline = time.monotonic() + 20.0
            while pub.get_subscription_count() == 0 or not client.service_is_ready():
                assert time.monotonic() < deadline, 'no discovery'
                time.sleep(0.02)
            while len(got) < 5 or len(ticks) < 3 or not served:
                assert time.monotonic() < deadline, (len(got), len(ticks), len(served))
                pub.publish(String(data='x'))
                if not served:
                    client.call_async(Trigger.Request())
                time.sleep(0.05)
        except AssertionError as err:
            errors.append(err)
        finally:
            ctx.try_shutdown()

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    t0 = time.monotonic()
    try:
        spin(node, make_executor(name, context=ctx))
    except ExternalShutdownException:  # as rclpy.spin, when the shutdown comes mid-wait
        pass
    th.join(5.0)
    assert not errors, errors
    assert len(got) >= 5 and len(ticks) >= 3 and served
    assert time.monotonic() - t0 < 25.0
    node.destroy_node()
    other.destroy_node()


def test_new_settings_are_validated():
    from estimator.settings import NodeSettings

    assert NodeSettings().message_path == 'raw' and NodeSettings().executor == 'events'
    assert (NodeSettings().publish_every_n, NodeSettings().publish_max_rate) == (1, 0.0)
    for bad, words in (({'publish_every_n': 2.5}, 'integer'), ({'publish_every_n': 0}, 'in'),
                       ({'publish_max_rate': -1.0}, 'in'), ({'message_path': 'cdr'}, 'raw'),
                       ({'executor': 'multi'}, 'single_threaded')):
        with pytest.raises(ValueError, match=words):
            NodeSettings(**bad)
    assert NodeSettings(publish_max_rate=50).publish_max_rate == 50.0
