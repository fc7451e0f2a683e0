"""The replay's zstd paths: zstandard where it gives rosbags' bytes, rosbags' zstd elsewhere.

``mcapio.decompress_chunk`` must give rosbags' ``decompress`` result, or raise its error, on
every input: one frame (with and without its content size), several frames, a wrong size, a
wrong CRC, corrupt data, another compression, and without zstandard installed.
``bag._zstd_fast`` (the output chunks) must give the bytes of rosbags' zstd module at level 1,
with its reused zstandard compressors and without them.
"""

import zlib

from conftest import BAGS_DIR
import numpy as np
import pytest
from rosbags.rosbag2.storage_mcap import decompress, zstd

from estimator import mcapio, replay

RECORDS = bytes(range(256)) * 4000 + b'tail'


def _frame_without_size(data):
    """Return a zstd frame of ``data`` whose header does not state its content size."""
    import zstandard
    return zstandard.ZstdCompressor(level=1, write_content_size=False).compress(data)


def _outcome(fn, *args):
    try:
        return 'ok', fn(*args)
    except Exception as err:  # noqa: B902 - the error is the outcome compared
        return type(err).__name__, str(err)


CASES = [
    ('one frame', zstd.compress(RECORDS, level=1), 'zstd', len(RECORDS), 0),
    ('one frame, crc', zstd.compress(RECORDS, level=1), 'zstd', len(RECORDS),
     zlib.crc32(RECORDS)),
    ('no content size', 'nosize', 'zstd', len(RECORDS), 0),
    ('two frames', zstd.compress(RECORDS[:5000], level=1) + zstd.compress(RECORDS[5000:]),
     'zstd', len(RECORDS), 0),
    ('size too small', zstd.compress(RECORDS, level=1), 'zstd', len(RECORDS) - 1, 0),
    ('size too large', zstd.compress(RECORDS, level=1), 'zstd', len(RECORDS) + 1, 0),
    ('bad crc', zstd.compress(RECORDS, level=1), 'zstd', len(RECORDS), 12345),
    ('corrupt', zstd.compress(RECORDS, level=1)[:-40] + bytes(40), 'zstd', len(RECORDS), 0),
    ('garbage', b'not zstd at all', 'zstd', 15, 0),
    ('uncompressed', RECORDS, '', len(RECORDS), 0),
    ('unknown', RECORDS, 'brotli', len(RECORDS), 0),
]


@pytest.mark.parametrize('name,data,compression,size,crc', CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize('with_zstandard', [True, False])
def test_decompress_chunk_is_rosbags_decompress(monkeypatch, name, data, compression, size,
                                                crc, with_zstandard):
    if data == 'nosize':
        data = _frame_without_size(RECORDS)
    if not with_zstandard:
        monkeypatch.setattr(mcapio, 'zstandard', None)
    calls = []
    monkeypatch.setattr(mcapio, 'decompress', lambda *a: calls.append(1) or decompress(*a))
    want = _outcome(decompress, data, compression, size, crc)
    got = _outcome(mcapio.decompress_chunk, data, compression, size, crc)
    assert got == want
    # zstandard alone decompresses a good single frame; everything else reaches rosbags
    fast = with_zstandard and name in ('one frame', 'one frame, crc', 'no content size')
    assert bool(calls) != fast
    if name.startswith(('one frame', 'no content', 'two frames', 'uncompressed')):
        assert want == ('ok', RECORDS)
    else:
        assert want[0] != 'ok'


def test_replay_without_zstandard_is_the_same(monkeypatch):
    src = BAGS_DIR / 'seed_reference'
    fast = replay.replay_bag(src)
    calls = []
    monkeypatch.setattr(mcapio, 'zstandard', None)
    monkeypatch.setattr(mcapio, 'decompress', lambda *a: calls.append(1) or decompress(*a))
    slow = replay.replay_bag(src)
    assert calls  # rosbags' decompressor read the chunks
    assert np.array_equal(fast.stamps_ns, slow.stamps_ns) and len(fast.stamps_ns) > 1000
    assert np.array_equal(fast.q, slow.q)
    assert fast.metrics == slow.metrics and fast.counters == slow.counters


@pytest.mark.parametrize('pooled', [True, False])
def test_output_compression_is_rosbags_zstd_level_1(monkeypatch, pooled):
    from estimator import bag
    if not pooled:  # another libzstd behind zstandard (or none): rosbags' zstd module
        monkeypatch.setattr(bag, '_same_libzstd', lambda: False)
        monkeypatch.setattr(bag, '_ZSTD_POOL', [])
    rng = np.random.default_rng(5)
    datas = [b'', b'x', RECORDS, rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes(),
             (np.arange(200_000) % 97).astype(np.uint8).tobytes() * 3]
    for _ in range(2):  # the second round reuses the pooled compressors
        for data in datas:
            assert bag._zstd_fast(data) == zstd.compress(data, level=1)
    assert len(bag._ZSTD_POOL) == (1 if pooled else 0)
