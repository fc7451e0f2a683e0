"""The replay's bulk bag I/O: MCAP chunks read with numpy, chunks written with numpy.

Each fast path is compared with rosbags on the same bag (messages, order, bytes), and each
fallback is provoked: another storage, overlapping chunks, a message index that misses a
message, a definition other than Jazzy's, big-endian and odd-length messages, corruption.
"""

import io
import shutil

from conftest import BAGS_DIR, BROAD_DIR
import numpy as np
import pytest
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from ruamel.yaml import YAML

from estimator import bag, mcapio, metrics, replay
from estimator.cdr import encode_diagnostic_array

TOPICS = (replay.IMU_TOPIC, replay.MAG_TOPIC, replay.GT_TOPIC)


def _rosbags_messages(path, topics=TOPICS):
    with bag.open_reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]


def _fast_messages(path, topics=TOPICS):
    fast = mcapio.open_bag(path)
    assert fast is not None, path
    with fast:
        have = [t for t in topics if t in fast.topics]
        cids = fast.channel_ids(have)
        out = []
        for chunk in fast.plan(have):
            log, chan, offs, lens, data = fast.read_chunk(chunk, cids)
            out += [(cids[c], t, data[o:o + n].tobytes()) for t, c, o, n in
                    zip(log.tolist(), chan.tolist(), offs.tolist(), lens.tolist())]
        return out


def _messages(path):
    with bag.open_reader(path) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


@pytest.mark.parametrize('name', ['auv_waves', 'seed_reference', 'seed_substeps'])
def test_mcap_chunks_read_as_rosbags_reads_them(name):
    path = BAGS_DIR / name
    assert _fast_messages(path) == _rosbags_messages(path)
    with mcapio.open_bag(path) as fast:
        assert fast.info() == bag.bag_info(path)


def test_mcap_chunks_of_a_broad_bag():
    path = BROAD_DIR / '07_undisturbed_fast_rotation_B'
    if not (path / 'metadata.yaml').exists():
        pytest.skip('needs the BROAD data')
    got, ref = _fast_messages(path), _rosbags_messages(path)
    assert len(got) > 100000 and got == ref


def _small_bag(path, n=300, big_endian_every=0, frame_every=0):
    """Write IMU, magnetometer and pose messages; some big-endian or with a longer frame."""
    rng = np.random.default_rng(4)
    with bag.BagWriter(path) as w:
        for topic, msgtype in zip(TOPICS, (bag.IMU, bag.MAG, bag.POSE)):
            w.add_topic(topic, msgtype)
        for k in range(n):
            t = 10**18 + k * 10_000_000
            frame = 'imu_link_long' if frame_every and k % frame_every == 0 else 'imu_link'
            imu = bag.imu_msg(t, frame, rng.normal(size=3) * 0.1, [0, 0, 9.8] +
                              rng.normal(size=3) * 0.1)
            raw = bag.TYPESTORE.serialize_cdr(
                imu, bag.IMU, little_endian=not (big_endian_every and k % big_endian_every == 0))
            w.write(replay.IMU_TOPIC, t, bytes(raw))
            w.write(replay.MAG_TOPIC, t + 3, bag.mag_msg(t + 3, 'imu_link', [2e-5, 0, -4e-5]))
            w.write(replay.GT_TOPIC, t, bag.pose_msg(t, 'world', [0, 0, 0, 1]))
    return path


def _same_replay(src, tmp_path):
    ref = replay.replay_bag(src, tmp_path / 'ref', stream=False)
    got = replay.replay_bag(src, tmp_path / 'got')
    np.testing.assert_array_equal(got.q, ref.q)
    np.testing.assert_array_equal(got.stamps_ns, ref.stamps_ns)
    assert got.metrics == ref.metrics and got.counters == ref.counters
    assert _messages(tmp_path / 'got') == _messages(tmp_path / 'ref')
    return got


def test_big_endian_and_odd_length_messages_replay_as_rosbags_decodes_them(tmp_path):
    src = _small_bag(tmp_path / 'mixed', big_endian_every=7, frame_every=5)
    assert mcapio.open_bag(src) is not None  # read with numpy, decoded with the fallbacks
    got = _same_replay(src, tmp_path)
    assert got.n_estimates == 300


def test_overlapping_chunks_are_read_by_rosbags(tmp_path, monkeypatch):
    """Log times that go back across a chunk boundary: rosbags merges, so rosbags reads."""
    monkeypatch.setattr(bag, 'MCAP_CHUNK_BYTES', 4096)
    src = tmp_path / 'overlap'
    msgs = _rosbags_messages(BAGS_DIR / 'seed_reference')[:3000]
    items = [(topic, t - (2_000_000_000 if k % 500 == 250 else 0), raw)
             for k, (topic, t, raw) in enumerate(msgs)]
    with bag.BagWriter(src) as w:
        for topic, msgtype in zip(TOPICS, (bag.IMU, bag.MAG, bag.POSE)):
            w.add_topic(topic, msgtype)
        w.write_raw_many(items)
    with mcapio.open_bag(src) as fast:
        assert len(fast.chunks) > 10 and fast.plan(list(TOPICS)) is None
    calls = []
    rosbags_batches = replay._rosbags_batches

    def recording(*args):
        calls.append(args)
        return rosbags_batches(*args)
    monkeypatch.setattr(replay, '_rosbags_batches', recording)
    _same_replay(src, tmp_path)
    assert calls


def test_other_storage_and_definitions_are_read_by_rosbags(tmp_path):
    sq = _small_bag(tmp_path / 'sq', n=10)
    shutil.rmtree(sq)
    with bag.BagWriter(sq, storage='sqlite3') as w:
        w.add_topic(replay.IMU_TOPIC, bag.IMU)
        w.write(replay.IMU_TOPIC, 1, bag.imu_msg(1, 'a', [0, 0, 0], [0, 0, 9.8]))
    assert mcapio.open_bag(sq) is None
    assert mcapio.open_bag(tmp_path / 'missing') is None
    imu_def = bag.TYPESTORE.generate_msgdef(bag.IMU)[0]
    assert mcapio._jazzy_definition(bag.IMU, 'ros2msg', imu_def)
    renamed = imu_def.replace(' angular_velocity\n', ' angular_rate\n', 1)
    assert renamed != imu_def
    assert not mcapio._jazzy_definition(bag.IMU, 'ros2msg', renamed)
    assert not mcapio._jazzy_definition(bag.IMU, 'ros2idl', imu_def)
    # A bag whose Imu definition is not Jazzy's: rosbags decodes it with its own.
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(renamed, bag.IMU))
    other = tmp_path / 'other'
    with bag.BagWriter(other) as w:
        w._connections[replay.IMU_TOPIC] = w._writer.add_connection(
            replay.IMU_TOPIC, bag.IMU, msgdef=renamed, rihs01=store.hash_rihs01(bag.IMU))
        w.write(replay.IMU_TOPIC, 1, bag.imu_msg(1, 'a', [0, 0, 0], [0, 0, 9.8]))
    assert mcapio.open_bag(other) is None


def test_message_index_that_misses_a_message_falls_back_to_the_walk(tmp_path, monkeypatch):
    src = _small_bag(tmp_path / 'idx', n=200)
    ref = _fast_messages(src)
    orig = mcapio.McapBag._message_offsets

    def missing_one(self, *args):
        offs = orig(self, *args)
        return np.delete(offs, len(offs) // 2)
    monkeypatch.setattr(mcapio.McapBag, '_message_offsets', missing_one)
    walks = []
    walk = mcapio.McapBag._walk

    def recording(raw, a, b, every):
        walks.append(every)
        return walk(raw, a, b, every)
    monkeypatch.setattr(mcapio.McapBag, '_walk', staticmethod(recording))
    assert _fast_messages(src) == ref
    assert True in walks  # the whole chunk was walked
    monkeypatch.setattr(mcapio.McapBag, '_message_offsets', lambda self, *a: None)
    assert _fast_messages(src) == ref == _rosbags_messages(src)


def test_corrupt_chunk_is_a_bag_error(tmp_path):
    src = _small_bag(tmp_path / 'c', n=2000)
    f = next(src.glob('*.mcap'))
    data = bytearray(f.read_bytes())
    with mcapio.open_bag(src) as fast:
        offset = sorted(fast.chunks)[1][0]
    data[offset + 200:offset + 400] = bytes(200)
    f.write_bytes(bytes(data))
    # zstd without a checksum may decompress the damage into bad records or bad CDR
    with pytest.raises(bag.BagError, match='corrupt or truncated|cannot decode'):
        replay.replay_bag(src, tmp_path / 'out')
    assert not (tmp_path / 'out').exists()


def test_write_tables_equals_write_per_message(tmp_path):
    """Tables with messages woven in, over two chunks: the very same file as write()."""
    rng = np.random.default_rng(8)
    m = 3000
    stamps = 10**18 + np.arange(m, dtype=np.int64) * 5_000_000
    pose = bag.encode_stamped(stamps, 'world', rng.normal(size=(m, 7)), bag.POSE, as_rows=True)
    imu = bag.encode_stamped(stamps, 'imu', rng.normal(size=(m, 37)), bag.IMU, as_rows=True)
    extra = [(j, '/diagnostics', int(stamps[min(j, m - 1)]),
              encode_diagnostic_array(int(stamps[min(j, m - 1)]), '', [
                  (0, 'n', 'ok', 'hw', [('k', str(j))])])) for j in (0, 0, 5, 333, 2100, m, m + 4)]
    topics = (('/pose', bag.POSE), ('/imu', bag.IMU), ('/diagnostics', replay.DIAG_ARRAY))
    for name in ('one', 'tab'):
        with bag.BagWriter(tmp_path / name, compression='none') as w:
            for topic, msgtype in topics:
                w.add_topic(topic, msgtype)
            if name == 'tab':
                w.write_tables([('/pose', stamps[:400], pose[:400]),
                                ('/imu', stamps[:400], imu[:400])],
                               [e for e in extra if e[0] < 400])
                w.write_tables([('/pose', stamps[400:], pose[400:]),
                                ('/imu', stamps[400:], imu[400:])],
                               [(e[0] - 400,) + e[1:] for e in extra if e[0] >= 400])
            else:
                d = 0
                for j in range(m):
                    while d < len(extra) and extra[d][0] <= j:
                        w.write(*extra[d][1:])
                        d += 1
                    w.write('/pose', int(stamps[j]), pose[j].tobytes())
                    w.write('/imu', int(stamps[j]), imu[j].tobytes())
                for e in extra[d:]:
                    w.write(*e[1:])
    a = (tmp_path / 'one' / 'one.mcap').read_bytes()
    b = (tmp_path / 'tab' / 'tab.mcap').read_bytes()
    assert len(a) > 1.2 * 2**20 and a.replace(b'one', b'xxx') == b.replace(b'tab', b'xxx')
    with bag.BagWriter(tmp_path / 'bad') as w:
        w.add_topic('/pose', bag.POSE)
        with pytest.raises(ValueError, match='same number of rows'):
            w.write_tables([('/pose', stamps[:3], pose[:2])])
        with pytest.raises(ValueError, match='in order of row'):
            w.write_tables([('/pose', stamps[:3], pose[:3])],
                           [(2, '/pose', 1, pose[0].tobytes()), (1, '/pose', 1, b'')])


def test_bulk_chunks_are_zstd_and_readable_by_the_mcap_library(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = tmp_path / 'out'
    replay.replay_bag(BAGS_DIR / 'seed_reference', out)
    with open(next(out.glob('*.mcap')), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes.values()} == {'zstd'} \
            if isinstance(summary.chunk_indexes, dict) else \
            {c.compression for c in summary.chunk_indexes} == {'zstd'}
        n = sum(1 for _ in reader.iter_decoded_messages())
    assert n == sum(c for _, c in bag.bag_info(out)['topics'].values()) > 3000


def test_diagnostic_array_bytes_equal_rosbags():
    t = bag.TYPESTORE.types
    cases = [(123456789012, '', [(1, 'a: b', 'msg', 'imu', [('k', 'v'), ('k2', 'v\u00e9')])]),
             (-5, 'xy', []), (7, 'abc', [(0, '', '', '', []), (2, 'n', 'mm', 'h', [('', '')])])]
    for stamp, frame, statuses in cases:
        msg = t[replay.DIAG_ARRAY](header=bag.header(stamp, frame), status=[
            t['diagnostic_msgs/msg/DiagnosticStatus'](
                level=lv, name=n, message=m, hardware_id=h,
                values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in kv])
            for lv, n, m, h, kv in statuses])
        assert encode_diagnostic_array(stamp, frame, statuses) == \
            bag.serialize(msg, replay.DIAG_ARRAY)
    with pytest.raises(ValueError, match='int32'):
        encode_diagnostic_array(2**31 * 10**9, '', [])


def test_metadata_yaml_reads_back_the_same_in_ruamel():
    data = {'rosbag2_bagfile_information': {
        'custom_data': {k: k for k in ('yes', 'No', 'on', '0o10', '1_000', 'null', '', '~',
                                       '.inf', '12', '1e3', 'a: b', '- x', 'x\ny', '#c',
                                       'caf\u00e9', "it's", 'plain_name', '/imu/data')},
        'message_count': 12, 'topics': [{'name': '/a', 'offered_qos_profiles': []}]}}
    buf = io.StringIO()
    bag._LibYaml().dump(data, buf)
    assert YAML(typ='safe').load(buf.getvalue()) == data
    assert 'plain_name: plain_name' in buf.getvalue()


def test_surely_positive_definite_implies_eigvalsh_positive():
    rng = np.random.default_rng(2)
    n = 20000
    for d in (2, 3):
        a = rng.normal(size=(n, d, d))
        s = a @ a.transpose(0, 2, 1) * 10.0 ** rng.uniform(-12, 2, size=(n, 1, 1))
        s[:n // 4] -= np.eye(d) * rng.uniform(0, 1e-3, size=(n // 4, 1, 1)) * \
            np.trace(s[:n // 4], axis1=1, axis2=2)[:, None, None]
        s[n // 4:n // 2, 1, 0] += rng.normal(size=n // 4) * 1e-3  # not symmetric
        sure = metrics._surely_positive_definite(s)
        pd = np.linalg.eigvalsh(s)[:, 0] > 0.0
        assert not np.any(sure & ~pd) and sure.mean() > 0.5 and (pd & ~sure).any()


def test_world_frame_of_the_metadata_without_rosbags(tmp_path, monkeypatch):
    """``bag_world_frame`` reads an MCAP bag's metadata itself, others through rosbags."""
    assert bag.bag_world_frame(BAGS_DIR / 'auv_waves') == 'ned'
    calls = []
    info = bag.bag_info
    monkeypatch.setattr(bag, 'bag_info', lambda p: calls.append(p) or info(p))
    assert bag.bag_world_frame(BAGS_DIR / 'auv_waves') == 'ned' and calls == []
    sq = tmp_path / 'sq'
    with bag.BagWriter(sq, storage='sqlite3', custom_data={'world_frame': 'nwu'}) as w:
        w.add_topic(replay.IMU_TOPIC, bag.IMU)
    assert bag.bag_world_frame(sq) == 'nwu' and calls == [sq]
