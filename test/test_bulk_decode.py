"""Fast paths of the replay: bulk CDR decoding/encoding equal rosbags, streaming equals sorting."""

import shutil

import numpy as np
import pytest

from conftest import BAGS_DIR, BROAD_DIR
from estimator import bag
from estimator import replay

TYPES = (bag.IMU, bag.MAG, bag.POSE)
ODD_FRAME_IDS = ('', 'a', 'abc', 'abcd', 'abcdefg', 'x' * 100, 'imu_link', 'caf\u00e9')


def _reference(raws, msgtype):
    """Return what rosbags decodes: stamps, frame ids and the flat float64 fields."""
    msgs = [bag.deserialize(r, msgtype) for r in raws]
    return (np.array([bag.stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64),
            [m.header.frame_id for m in msgs],
            np.array([bag._flat_values(m, msgtype) for m in msgs]).reshape(len(msgs), -1))


def _assert_same(raws, msgtype, expect_fallback=None):
    st, ids, vals, n_fallback = bag.decode_stamped(raws, msgtype)
    ref_st, ref_ids, ref_vals = _reference(raws, msgtype)
    np.testing.assert_array_equal(st, ref_st)
    assert ids == ref_ids
    # Bitwise, so that NaN payloads and -0.0 count too.
    np.testing.assert_array_equal(vals.view(np.uint64), ref_vals.view(np.uint64))
    if expect_fallback is not None:
        assert n_fallback == expect_fallback
    return n_fallback


def _random_msg(msgtype, rng, frame_id, stamp_ns):
    if msgtype == bag.IMU:
        return bag.imu_msg(stamp_ns, frame_id, rng.normal(size=3), rng.normal(size=3),
                           orientation=rng.normal(size=4), orientation_cov=rng.normal(size=9),
                           gyro_cov=rng.normal(size=9), accel_cov=rng.normal(size=9))
    if msgtype == bag.MAG:
        return bag.mag_msg(stamp_ns, frame_id, rng.normal(size=3), rng.normal(size=9))
    return bag.pose_msg(stamp_ns, frame_id, rng.normal(size=4), rng.normal(size=3))


def _bundled_raws():
    out = {t: [] for t in TYPES}
    for path in sorted(p for p in BAGS_DIR.iterdir() if (p / 'metadata.yaml').exists()):
        with bag.open_reader(path) as reader:
            for conn, _, raw in reader.messages():
                if conn.msgtype in out:
                    out[conn.msgtype].append(raw)
    return out


def test_bulk_decode_equals_rosbags_on_bundled_bags():
    raws = _bundled_raws()
    for msgtype in TYPES:
        assert len(raws[msgtype]) > 1000, msgtype
        for i in range(0, len(raws[msgtype]), 1024):
            _assert_same(raws[msgtype][i:i + 1024], msgtype, expect_fallback=0)


def test_bulk_decode_equals_rosbags_on_a_broad_bag():
    path = BROAD_DIR / '02_undisturbed_slow_rotation_B'
    if not path.exists():
        pytest.skip(f'BROAD data not found at {path} (see bags/README.md)')
    raws = {t: [] for t in TYPES}
    with bag.open_reader(path) as reader:
        for conn, _, raw in reader.messages():
            raws[conn.msgtype].append(raw)
    for msgtype in TYPES:
        # Every 7th message keeps the test fast; all of them decode through one layout.
        _assert_same(raws[msgtype][::7], msgtype, expect_fallback=0)


@pytest.mark.parametrize('msgtype', TYPES)
def test_odd_frame_id_lengths_mixed_in_one_batch(msgtype):
    rng = np.random.default_rng(11)
    stamps = [0, 1, 999_999_999, 1_000_000_000, -1, -1_500_000_001, 2**31 * 10**9 - 1]
    msgs = [_random_msg(msgtype, rng, fid, stamps[i % len(stamps)])
            for i, fid in enumerate(ODD_FRAME_IDS * 3)]
    raws = [bag.serialize(m) for m in msgs]
    rng.shuffle(raws)
    _assert_same(raws, msgtype, expect_fallback=0)
    # Two frame ids of one length in one group: decoded per message.
    same_len = [bag.serialize(_random_msg(msgtype, rng, f, 5)) for f in ('imu_a', 'imu_b') * 4]
    _assert_same(same_len, msgtype, expect_fallback=0)


@pytest.mark.parametrize('msgtype', TYPES)
def test_big_endian_and_malformed_messages_fall_back_to_rosbags(msgtype):
    rng = np.random.default_rng(12)
    msgs = [_random_msg(msgtype, rng, fid, 10**18 + i) for i, fid in enumerate(ODD_FRAME_IDS)]
    little = [bag.serialize(m) for m in msgs]
    big = [bytes(bag.TYPESTORE.serialize_cdr(m, msgtype, little_endian=False)) for m in msgs]
    assert big[0] != little[0]
    _assert_same(big, msgtype, expect_fallback=len(big))
    mixed = little + big
    _assert_same(mixed, msgtype, expect_fallback=len(big))
    # A trailing byte makes the length not add up: rosbags decodes it (and ignores the byte).
    _assert_same([little[1] + b'\x00'] + little, msgtype, expect_fallback=1)
    # Truncated bytes: the fallback raises rosbags' error as BagError.
    with pytest.raises(bag.BagError, match='cannot decode'):
        bag.decode_stamped([little[2][:30]] + little, msgtype)


def test_non_finite_values_pass_bit_for_bit():
    msg = bag.imu_msg(7, 'imu_link', [np.nan, np.inf, -0.0], [1.0, -np.inf, 3.0])
    raws = [bag.serialize(msg)] * 3
    n = _assert_same(raws, bag.IMU, expect_fallback=0)
    assert n == 0


@pytest.mark.parametrize('msgtype', TYPES)
def test_fast_false_decodes_everything_with_rosbags(msgtype):
    rng = np.random.default_rng(13)
    raws = [bag.serialize(_random_msg(msgtype, rng, 'imu_link', i)) for i in range(20)]
    fast = bag.decode_stamped(raws, msgtype)
    slow = bag.decode_stamped(raws, msgtype, fast=False)
    assert fast[3] == 0 and slow[3] == 20
    np.testing.assert_array_equal(fast[0], slow[0])
    assert fast[1] == slow[1]
    np.testing.assert_array_equal(fast[2], slow[2])


@pytest.mark.parametrize('msgtype', TYPES)
@pytest.mark.parametrize('frame_id', ODD_FRAME_IDS)
def test_bulk_encode_equals_rosbags_serialize(msgtype, frame_id):
    rng = np.random.default_rng(len(frame_id))
    stamps = np.array([0, 1, 1_700_000_000_123_456_789, -1, -2_000_000_001], dtype=np.int64)
    msgs = [_random_msg(msgtype, rng, frame_id, s) for s in stamps]
    vals = np.array([bag._flat_values(m, msgtype) for m in msgs])
    out = bag.encode_stamped(stamps, frame_id, vals, msgtype)
    assert out == [bag.serialize(m) for m in msgs]


def test_encode_rejects_bad_shapes_and_stamps():
    with pytest.raises(ValueError, match='shape'):
        bag.encode_stamped([1, 2], 'a', np.zeros((2, 6)), bag.POSE)
    with pytest.raises(ValueError, match='int32'):
        bag.encode_stamped([2**31 * 10**9], 'a', np.zeros((1, 7)), bag.POSE)
    with pytest.raises(ValueError, match='no fast CDR path'):
        bag.decode_stamped([b''], 'std_msgs/msg/String')


def _messages(path):
    with bag.open_reader(path) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _assert_same_replay(a, b):
    for name in ('stamps_ns', 'q', 'sigma', 'trace', 'gyro_bias', 'accel_bias', 'nis_accel',
                 'gt_stamps_ns', 'gt_q'):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.metrics == b.metrics and a.counters == b.counters
    assert (a.imu_count, a.mag_count) == (b.imu_count, b.mag_count)
    assert [(t, d.level, d.message, d.values) for t, d in a.diagnostics] == \
        [(t, d.level, d.message, d.values) for t, d in b.diagnostics]


@pytest.mark.parametrize('chunk', [7, 1024])
def test_streamed_replay_equals_sorted_replay(tmp_path, monkeypatch, chunk):
    src = tmp_path / 'auv_waves_40s'
    _write_lagged_bag(src, BAGS_DIR / 'auv_waves', 0, every=1, seconds=40.0)
    monkeypatch.setattr(replay, 'CHUNK_SIZE', chunk)
    ref = replay.replay_bag(src, tmp_path / 'ref', stream=False)
    got = replay.run_stream(src, output=tmp_path / 'got')
    _assert_same_replay(ref, got)
    assert got.metrics['matched'] > 1000
    ref_msgs, got_msgs = _messages(tmp_path / 'ref'), _messages(tmp_path / 'got')
    assert len(ref_msgs) > 8000
    assert got_msgs == ref_msgs


def _write_lagged_bag(path, src, lag_ns, every, seconds=30.0):
    """Copy the first ``seconds`` of ``src``, every ``every``-th IMU message logged late.

    Late: log time = header stamp + lag_ns.
    """
    with bag.open_reader(src) as reader, bag.BagWriter(path) as w:
        for conn in reader.connections:
            w.add_topic(conn.topic, conn.msgtype)
        k = 0
        end = reader.start_time + int(seconds * 1e9)
        for conn, t, raw in reader.messages(stop=end):
            if conn.topic == replay.IMU_TOPIC:
                k += 1
                if k % every == 0:
                    t += lag_ns
            w.write(conn.topic, t, raw)


@pytest.mark.parametrize('lag_s', [0.5, 10.0])
def test_lagging_stamps_stream_or_fall_back_to_the_same_result(tmp_path, monkeypatch, lag_s):
    # Batches shorter than the lag (the bag holds 30 s, about 4000 messages): a stamp beyond
    # the reorder window then arrives after later ones were replayed.
    monkeypatch.setattr(replay, 'CHUNK_SIZE', 1024)
    src = tmp_path / 'lagged'
    _write_lagged_bag(src, BAGS_DIR / 'seed_reference', int(lag_s * 1e9), every=97,
                      seconds=30.0)
    ref = replay.replay_bag(src, tmp_path / 'ref', stream=False)
    got = replay.replay_bag(src, tmp_path / 'got')
    _assert_same_replay(ref, got)
    assert _messages(tmp_path / 'got') == _messages(tmp_path / 'ref')
    if lag_s * 1e9 > replay.REORDER_WINDOW_NS:
        with pytest.raises(replay._OutOfOrder):
            replay.run_stream(src)
    else:
        _assert_same_replay(ref, replay.run_stream(src))


def test_streamed_replay_cli_output_and_errors(tmp_path):
    src = tmp_path / 'small'
    shutil.copytree(BAGS_DIR / 'seed_reference', src)
    with pytest.raises(ValueError, match='must not be the input'):
        replay.run_stream(src, output=src)
    with pytest.raises(bag.BagError, match='no IMU topic'):
        replay.run_stream(src, imu_topic='/nope')


def test_streamed_replay_passes_message_covariances(tmp_path):
    """With covariances in the messages, both paths hand the core the same fields."""
    from estimator.settings import NodeSettings
    src = tmp_path / 'with_cov'
    rng = np.random.default_rng(21)
    with bag.open_reader(BAGS_DIR / 'auv_waves') as reader, bag.BagWriter(src) as w:
        for conn in reader.connections:
            w.add_topic(conn.topic, conn.msgtype)
        for conn, t, raw in reader.messages(stop=reader.start_time + 20 * 10**9):
            msg = bag.deserialize(raw, conn.msgtype)
            scale = float(rng.uniform(0.5, 2.0))
            if conn.msgtype == bag.MAG:
                msg.magnetic_field_covariance = np.diag([1e-14, 2e-14, 3e-14]).ravel() * scale
            elif conn.msgtype == bag.IMU:
                msg.linear_acceleration_covariance = np.eye(3).ravel() * 0.01 * scale
                msg.angular_velocity_covariance = np.eye(3).ravel() * 1e-4 * scale
            w.write(conn.topic, t, msg)
    names = {f for f in NodeSettings.__dataclass_fields__}
    ns = NodeSettings(use_message_covariance=True) if 'use_message_covariance' in names \
        else NodeSettings()
    ref = replay.replay_bag(src, tmp_path / 'ref', node_settings=ns, stream=False)
    got = replay.replay_bag(src, tmp_path / 'got', node_settings=ns)
    _assert_same_replay(ref, got)
    assert _messages(tmp_path / 'got') == _messages(tmp_path / 'ref')
