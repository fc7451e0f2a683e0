"""Tests of estimator.bag: round trips in both storages, MCAP readability, error handling."""

from pathlib import Path
import shutil

import numpy as np
import pytest

from estimator import bag

T0 = 1_700_000_000_123_456_789


def _make_data(n=50, seed=3):
    rng = np.random.default_rng(seed)
    stamps = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        'stamps_ns': stamps,
        'gyro': rng.normal(size=(n, 3)),
        'accel': rng.normal(size=(n, 3)) + [0.0, 0.0, 9.8],
        'mag': rng.normal(size=(n, 3)) * 4e-5,
        'q': q,
        'position': rng.normal(size=(n, 3)),
    }


def _write(path, d, storage='mcap', custom_data=None):
    with bag.BagWriter(path, storage=storage, custom_data=custom_data) as w:
        w.add_topic('/imu/data_raw', bag.IMU)
        w.add_topic('/imu/mag', bag.MAG)
        w.add_topic('/ground_truth/pose', bag.POSE)
        for k, s in enumerate(d['stamps_ns']):
            w.write('/imu/data_raw', s, bag.imu_msg(s, 'imu_link', d['gyro'][k], d['accel'][k]))
            w.write('/imu/mag', s, bag.mag_msg(s, 'imu_link', d['mag'][k]))
            w.write('/ground_truth/pose', s,
                    bag.pose_msg(s, 'world', d['q'][k], d['position'][k]))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip_all_types(tmp_path, storage):
    d = _make_data()
    path = tmp_path / f'rt_{storage}'
    _write(path, d, storage=storage, custom_data={'scenario': 'x', 'seed': 7})
    arrays = bag.read_topic_arrays(path, ['/imu/data_raw', '/imu/mag', '/ground_truth/pose'])
    imu, mag, pose = (arrays[t] for t in ('/imu/data_raw', '/imu/mag', '/ground_truth/pose'))
    for a in (imu, mag, pose):
        assert a['stamps_ns'].dtype == np.int64
        np.testing.assert_array_equal(a['stamps_ns'], d['stamps_ns'])
        np.testing.assert_array_equal(a['log_ns'], d['stamps_ns'])
    np.testing.assert_array_equal(imu['gyro'], d['gyro'])
    np.testing.assert_array_equal(imu['accel'], d['accel'])
    np.testing.assert_array_equal(mag['mag'], d['mag'])
    np.testing.assert_array_equal(pose['q'], d['q'])
    np.testing.assert_array_equal(pose['position'], d['position'])
    assert imu['frame_id'] == 'imu_link' and pose['frame_id'] == 'world'
    info = bag.bag_info(path)
    assert info['topics']['/imu/data_raw'] == (bag.IMU, 50)
    assert info['custom_data'] == {'scenario': 'x', 'seed': '7'}
    meta = (path / 'metadata.yaml').read_text()
    assert 'version: 9' in meta
    assert f'storage_identifier: {storage}' in meta


def test_imu_without_orientation_marks_covariance():
    raw = bag.serialize(bag.imu_msg(T0, 'imu_link', [1, 2, 3], [4, 5, 6]))
    msg = bag.deserialize(raw, bag.IMU)
    assert msg.orientation_covariance[0] == -1.0
    assert bag.stamp_to_ns(msg.header.stamp) == T0
    assert (msg.angular_velocity.x, msg.linear_acceleration.z) == (1.0, 6.0)
    msg = bag.imu_msg(T0, 'imu_link', [0, 0, 0], [0, 0, 0], orientation=[0, 0, 1, 0],
                      orientation_cov=np.eye(3) * 0.01)
    assert msg.orientation.z == 1.0 and msg.orientation_covariance[0] == 0.01
    with pytest.raises(bag.BagError, match='cannot decode'):
        bag.deserialize(b'\x00\x01\x00\x00\x05', bag.IMU)


def test_negative_and_zero_stamps_split():
    assert bag.split_stamp(0) == (0, 0)
    assert bag.split_stamp(-1) == (-1, 999_999_999)
    assert bag.stamp_to_ns(bag.header(-1, 'a').stamp) == -1


def test_mcap_is_readable_by_mcap_ros2_reader(tmp_path):
    mcap_ros2_reader = pytest.importorskip('mcap_ros2.reader')
    d = _make_data(n=20)
    path = tmp_path / 'mc'
    _write(path, d)
    mcap_file = path / 'mc.mcap'
    assert mcap_file.exists()
    gyro, quats = [], []
    for m in mcap_ros2_reader.read_ros2_messages(str(mcap_file)):
        if m.channel.topic == '/imu/data_raw':
            av = m.ros_msg.angular_velocity
            gyro.append((av.x, av.y, av.z))
            assert m.log_time_ns == (m.ros_msg.header.stamp.sec * 1_000_000_000
                                     + m.ros_msg.header.stamp.nanosec)
        elif m.channel.topic == '/ground_truth/pose':
            o = m.ros_msg.pose.orientation
            quats.append((o.x, o.y, o.z, o.w))
    np.testing.assert_array_equal(np.array(gyro), d['gyro'])
    np.testing.assert_array_equal(np.array(quats), d['q'])


def test_mcap_chunks_are_zstd(tmp_path):
    from mcap.reader import make_reader
    path = tmp_path / 'z'
    _write(path, _make_data(n=5))
    with open(path / 'z.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {'zstd'}


def test_exception_leaves_nothing(tmp_path):
    path = tmp_path / 'failed'
    with pytest.raises(RuntimeError, match='boom'):
        with bag.BagWriter(path) as w:
            w.add_topic('/imu/data_raw', bag.IMU)
            w.write('/imu/data_raw', T0, bag.imu_msg(T0, 'imu_link', [0, 0, 0], [0, 0, 9.8]))
            raise RuntimeError('boom')
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_temporary_name_until_close(tmp_path):
    path = tmp_path / 'inflight'
    with bag.BagWriter(path) as w:
        w.add_topic('/imu/mag', bag.MAG)
        w.write('/imu/mag', T0, bag.mag_msg(T0, 'imu_link', [1e-5, 0, 0]))
        assert not path.exists()
        others = list(tmp_path.iterdir())
        assert len(others) == 1 and others[0].name.startswith('.inflight.partial-')
    assert path.is_dir() and sorted(p.name for p in path.iterdir()) == [
        'inflight.mcap', 'metadata.yaml']
    assert list(tmp_path.iterdir()) == [path]


def test_refuses_to_overwrite_unless_asked(tmp_path):
    path = tmp_path / 'b'
    _write(path, _make_data(n=3))
    with pytest.raises(bag.BagError, match='exists'):
        with bag.BagWriter(path):
            pass
    d = _make_data(n=4, seed=9)
    with bag.BagWriter(path, overwrite=True) as w:
        w.add_topic('/imu/mag', bag.MAG)
        for s, m in zip(d['stamps_ns'], d['mag']):
            w.write('/imu/mag', s, bag.mag_msg(s, 'imu_link', m))
    np.testing.assert_array_equal(bag.read_topic_arrays(path, ['/imu/mag'])['/imu/mag']['mag'],
                                  d['mag'])


def test_bad_arguments():
    with pytest.raises(ValueError, match='storage'):
        bag.BagWriter('x', storage='rosbag1')
    with pytest.raises(ValueError, match='mcap storage only'):
        bag.BagWriter('x', storage='sqlite3', compression='zstd')
    with pytest.raises(ValueError, match='3 elements'):
        bag.mag_msg(0, 'a', [1, 2])


def _one_line_bag_error(path, topics=('/imu/data_raw',)):
    with pytest.raises(bag.BagError) as info:
        bag.read_topic_arrays(path, topics)
    text = str(info.value)
    assert '\n' not in text and str(path) in text
    return text


def test_missing_and_non_bag_paths(tmp_path):
    assert 'does not exist' in _one_line_bag_error(tmp_path / 'nope')
    empty = tmp_path / 'empty'
    empty.mkdir()
    assert 'not a rosbag2 bag' in _one_line_bag_error(empty)
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'metadata.yaml').write_text('this: [is not, a bag\n')
    assert 'cannot open' in _one_line_bag_error(garbage)


def test_missing_topic(tmp_path):
    path = tmp_path / 'b'
    _write(path, _make_data(n=3))
    assert 'not in the bag' in _one_line_bag_error(path, ['/nothing'])


@pytest.mark.parametrize('keep', [0.5, 0.9])
def test_truncated_mcap(tmp_path, keep):
    src = tmp_path / 'src'
    _write(src, _make_data(n=400))
    dst = tmp_path / 'trunc'
    shutil.copytree(src, dst)
    mcap_file = Path(dst) / 'src.mcap'
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[:int(len(data) * keep)])
    assert 'truncated' in _one_line_bag_error(dst)


def test_corrupted_mcap_chunk(tmp_path):
    src = tmp_path / 'src'
    _write(src, _make_data(n=400))
    mcap_file = src / 'src.mcap'
    data = bytearray(mcap_file.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 64] = bytes(64)
    mcap_file.write_bytes(bytes(data))
    _one_line_bag_error(src)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_write_raw_many_equals_write_per_message(tmp_path, storage):
    d = _make_data(n=3000, seed=5)
    items = []
    for k, s in enumerate(d['stamps_ns']):
        items.append(('/imu/data_raw', int(s), bag.serialize(
            bag.imu_msg(s, 'imu_link', d['gyro'][k], d['accel'][k]))))
        items.append(('/ground_truth/pose', int(s), bag.serialize(
            bag.pose_msg(s, 'world', d['q'][k], d['position'][k]))))
    for name, many in (('wone', False), ('many', True)):
        with bag.BagWriter(tmp_path / name, storage=storage, compression='none') as w:
            w.add_topic('/imu/data_raw', bag.IMU)
            w.add_topic('/ground_truth/pose', bag.POSE)
            if many:
                w.write_raw_many(items[:10])
                w.write_raw_many(iter(items[10:]))
            else:
                for topic, t, raw in items:
                    w.write(topic, t, raw)
    got = {}
    for name in ('wone', 'many'):
        with bag.open_reader(tmp_path / name) as reader:
            got[name] = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        assert bag.bag_info(tmp_path / name)['topics']['/imu/data_raw'] == (bag.IMU, 3000)
    assert len(got['wone']) == 6000 and got['many'] == got['wone']
    if storage == 'mcap':  # more than one 1 MiB chunk, and the very same file
        assert (tmp_path / 'wone' / 'wone.mcap').stat().st_size > 1.2 * 2**20
        a = (tmp_path / 'wone' / 'wone.mcap').read_bytes()
        b = (tmp_path / 'many' / 'many.mcap').read_bytes()
        assert a.replace(b'wone', b'xxxx') == b.replace(b'many', b'xxxx')
    with bag.BagWriter(tmp_path / 'bad') as w:
        w.add_topic('/imu/data_raw', bag.IMU)
        with pytest.raises(ValueError, match='was not added'):
            w.write_raw_many([('/nope', 1, b'')])


def test_iter_raw_chunks(tmp_path):
    d = _make_data(n=25)
    path = tmp_path / 'chunks'
    _write(path, d)
    chunks = [list(c) for _, c in bag.iter_raw_chunks(
        path, ['/imu/mag', '/imu/data_raw'], chunk_size=7)]
    assert [len(c) for c in chunks] == [7] * 7 + [1]
    flat = [(c.topic, t) for chunk in chunks for c, t, _ in chunk]
    assert [t for _, t in flat] == sorted(t for _, t in flat)
    assert {t for t, _ in flat} == {'/imu/mag', '/imu/data_raw'}
    with pytest.raises(bag.BagError, match='not in the bag'):
        next(bag.iter_raw_chunks(path, ['/nope']))
    with pytest.raises(ValueError, match='chunk_size'):
        next(bag.iter_raw_chunks(path, ['/imu/mag'], chunk_size=0))
