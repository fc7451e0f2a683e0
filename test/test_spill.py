"""Tests of ``estimator.spill``: chunked row tables in an anonymous temporary file."""

import gc

import numpy as np
import pytest

from estimator import spill

COLUMNS = (('t', np.int64, ()), ('q', float, (4,)), ('v', float, (3,)))


def _rows(n, seed=0):
    rng = np.random.default_rng(seed)
    return [np.arange(n, dtype=np.int64) * 7, rng.normal(size=(n, 4)), rng.normal(size=(n, 3))]


def _fill(table, rows, cuts):
    """Append ``rows`` to ``table`` in batches ending at ``cuts``, half through reserve/commit."""
    s = 0
    for j, e in enumerate(list(cuts) + [len(rows[0])]):
        part = [a[s:e] for a in rows]
        if j % 2:
            table.append(part)
        else:
            buf, k = table.reserve(e - s)
            for b, a in zip(buf, part):
                b[k:k + e - s] = a
            table.commit(e - s)
        s = e


@pytest.mark.parametrize('cuts', [[], [1, 2, 50, 51, 300], list(range(37, 1234, 37))])
def test_table_spills_full_chunks_and_reads_them_back(cuts):
    """A chunk holds at most max(chunk, the largest batch) rows."""
    rows = _rows(1234)
    sp = spill.Spill()
    t = spill.Table(COLUMNS, sp, chunk=100)
    _fill(t, rows, cuts)
    t.seal()
    assert t.n == 1234 and not t.in_memory
    got = list(t.chunks())
    largest = max(np.diff([0] + cuts + [1234]))
    assert max(len(c[0]) for c in got) <= max(100, largest)
    if largest <= 100:
        assert len(got) >= 13
    for i, a in enumerate(rows):
        np.testing.assert_array_equal(np.concatenate([c[i] for c in got]), a)
    only_q = np.concatenate([c[0] for c in t.chunks(['q'])])
    np.testing.assert_array_equal(only_q, rows[1])
    arrays = t.arrays()
    assert t.in_memory and list(arrays) == ['t', 'q', 'v']
    for a, b in zip(arrays.values(), rows):
        np.testing.assert_array_equal(a, b)
        assert a.flags.c_contiguous
    sp.close()  # loaded rows stay readable
    np.testing.assert_array_equal(t.arrays()['v'], rows[2])


def test_table_without_a_spill_grows_in_memory_and_chunks_its_rows():
    rows = _rows(250, seed=1)
    t = spill.Table(COLUMNS, None, chunk=64)
    _fill(t, rows, [3, 64, 65, 200])
    assert t.in_memory and t.n == 250
    assert [len(c[0]) for c in t.chunks()] == [64, 64, 64, 58]
    np.testing.assert_array_equal(t.arrays()['q'], rows[1])
    m = spill.Table.from_arrays(COLUMNS, rows, chunk=100)
    assert [len(c[0]) for c in m.chunks(['t'])] == [100, 100, 50]
    np.testing.assert_array_equal(m.arrays()['t'], rows[0])
    empty = spill.Table(COLUMNS, spill.Spill(), chunk=8)
    empty.seal()
    assert list(empty.chunks()) == [] and empty.arrays()['q'].shape == (0, 4)
    with pytest.raises(ValueError, match='one array per column'):
        spill.Table.from_arrays(COLUMNS, rows[:2])
    with pytest.raises(ValueError, match='at least 1'):
        spill.Table(COLUMNS, None, chunk=0)


def test_closed_spill_refuses_reads_and_the_file_goes_with_its_owner():
    sp = spill.Spill()
    key = sp.put([np.arange(5.0)])
    obj = sp.put_object({'a': [1, 2]})
    np.testing.assert_array_equal(sp.get(key)[0], np.arange(5.0))
    assert sp.get_object(obj) == {'a': [1, 2]}
    f = sp._f
    sp.close()
    assert sp.closed and f.closed
    with pytest.raises(ValueError, match='closed'):
        sp.get(key)
    sp2 = spill.Spill()
    f2 = sp2._f
    del sp2
    gc.collect()
    assert f2.closed


def test_object_log_spills_every_chunk_items_in_order():
    sp = spill.Spill()
    log = spill.ObjectLog(sp, chunk=4)
    for i in range(11):
        log.append((i, f'item {i}'))
    assert log.n == 11 and len(log._keys) == 2 and len(log._items) == 3
    assert log.items() == [(i, f'item {i}') for i in range(11)]
    assert spill.ObjectLog(items=[1, 2]).items() == [1, 2]


def test_reblock_gives_the_same_blocks_however_the_input_is_cut():
    a = np.arange(1000)
    b = np.arange(1000) * 2.0

    def batches(cuts):
        edges = [0] + cuts + [1000]
        return [[a[s:e], b[s:e]] for s, e in zip(edges[:-1], edges[1:])]

    want = [[a[s:s + 96], b[s:s + 96]] for s in range(0, 1000, 96)]
    for cuts in ([], [1, 2, 3], [95, 96, 97, 500, 999], list(range(7, 1000, 7))):
        got = list(spill.reblock(batches(cuts), 96))
        assert len(got) == len(want)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g[0], w[0])
            np.testing.assert_array_equal(g[1], w[1])
    assert list(spill.reblock([], 5)) == []
    with pytest.raises(ValueError, match='at least 1'):
        list(spill.reblock([[a]], 0))
