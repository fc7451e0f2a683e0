"""Row tables kept in fixed-size chunks in an anonymous temporary file (bounded memory).

A replay makes one row per estimate and per ground-truth pose; holding them all in memory
makes its memory grow with the bag. A ``Table`` keeps at most one chunk of rows in memory
and appends each full chunk to a ``Spill``: one temporary file without a name on disk
(``tempfile.TemporaryFile``), so nothing is left behind on any exit, a crash included. The
chunks are plain file writes, read back with plain reads (not ``np.memmap``: mapped pages
would count in the process's resident memory). A reader goes over a table chunk by chunk
(``Table.chunks``), or loads it whole (``Table.arrays``) when it needs every row at once.
"""

import pickle
import tempfile
import weakref

import numpy as np


class Spill:
    """An anonymous temporary file of numpy blocks and pickled objects, appended in order.

    The file is closed (and so gone) after ``close`` or when this object is collected.
    """

    def __init__(self):
        self._f = tempfile.TemporaryFile(prefix='estimator-spill-')
        self._finalizer = weakref.finalize(self, self._f.close)
        self._end = 0

    @property
    def closed(self):
        """Return whether the file is closed."""
        return not self._finalizer.alive

    def close(self):
        """Close the file; its blocks cannot be read any more."""
        self._finalizer()

    def _seek(self, offset):
        if self.closed:
            raise ValueError('the spill file is closed: its rows are gone')
        self._f.seek(offset)
        return self._f

    def put(self, arrays):
        """Append ``arrays`` (numpy arrays); return the key that ``get`` reads them with."""
        f = self._seek(self._end)
        key = []
        for a in arrays:
            a = np.ascontiguousarray(a)
            key.append((f.tell(), a.dtype, a.shape))
            if a.size:
                f.write(memoryview(a).cast('B'))
        self._end = f.tell()
        return key

    def get(self, key, out=None):
        """Return the arrays stored under ``key`` (a ``put`` key or a selection of its items).

        :param out: arrays to read into (C-contiguous, the stored shapes), or None for new ones.
        """
        arrays = []
        for i, (offset, dtype, shape) in enumerate(key):
            a = np.empty(shape, dtype) if out is None else out[i]
            f = self._seek(offset)
            view = memoryview(a).cast('B') if a.size else b''
            done = 0
            while done < len(view):
                got = f.readinto(view[done:])
                if not got:
                    raise OSError('the spill file is shorter than what was written to it')
                done += got
            arrays.append(a)
        return arrays

    def put_object(self, obj):
        """Append one picklable object; return the key that ``get_object`` reads it with."""
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        f = self._seek(self._end)
        f.write(data)
        self._end = f.tell()
        return self._end - len(data), len(data)

    def get_object(self, key):
        """Return the object stored under ``key``."""
        offset, size = key
        data = self._seek(offset).read(size)
        if len(data) != size:
            raise OSError('the spill file is shorter than what was written to it')
        return pickle.loads(data)  # noqa: S301 - our own private, unnamed file


class Table:
    """Rows of fixed columns appended in order; at most one chunk of them in memory.

    With a ``spill`` every full chunk is written to it; without one all rows stay in memory.

    :param columns: ``((name, dtype, row shape), ...)``, e.g. ``('q', float, (4,))``.
    :param spill: the ``Spill`` for the full chunks, or None.
    :param chunk: rows per chunk (also the rows per item of ``chunks``), >= 1.
    """

    def __init__(self, columns, spill=None, chunk=65536):
        if int(chunk) < 1:
            raise ValueError(f'chunk must be at least 1 row, got {chunk}')
        self.names = tuple(name for name, _, _ in columns)
        self._specs = [(np.dtype(dtype), tuple(shape)) for _, dtype, shape in columns]
        self._spill = spill
        self.chunk = int(chunk)
        self._keys = []  # the spilled chunks, in order
        self._buf = None  # column arrays holding the rows not spilled, allocated when needed
        self._k = 0  # rows in _buf
        self.n = 0  # rows in all

    @classmethod
    def from_arrays(cls, columns, arrays, chunk=65536):
        """Return an in-memory table holding ``arrays`` (one per column, equally long)."""
        t = cls(columns, None, chunk)
        t._buf = [np.asarray(a, dtype=dtype).reshape((-1,) + shape)
                  for a, (dtype, shape) in zip(arrays, t._specs)]
        if len(t._buf) != len(t.names) or len({len(b) for b in t._buf}) > 1:
            raise ValueError('from_arrays needs one array per column, all equally long')
        t._k = t.n = len(t._buf[0])
        return t

    @property
    def in_memory(self):
        """Return whether every row is in memory (nothing spilled, or loaded by ``arrays``)."""
        return not self._keys

    def reserve(self, m):
        """Make room for ``m`` more rows; return ``(column arrays, k)``.

        Write the new rows to ``[k:k + m]`` of each column array, then call ``commit``.
        """
        cap = 0 if self._buf is None else len(self._buf[0])
        if self._k + m > cap:
            self.flush()
        if self._k + m > cap:
            old = self._buf if self._k else None  # rows kept in memory (no spill)
            cap = max(self.chunk, self._k + m, 2 * cap if old is not None else 0)
            self._buf = [np.empty((cap,) + shape, dtype) for dtype, shape in self._specs]
            for b, o in zip(self._buf, old or ()):
                b[:self._k] = o[:self._k]
        return self._buf, self._k

    def commit(self, m):
        """Count ``m`` rows written after ``reserve`` as appended."""
        self._k += m
        self.n += m

    def append(self, arrays):
        """Append rows: one array per column, equally long."""
        m = len(arrays[0])
        if m:
            buf, k = self.reserve(m)
            for b, a in zip(buf, arrays):
                b[k:k + m] = a
            self.commit(m)

    def flush(self):
        """Write the rows in memory to the spill (nothing without a spill)."""
        if self._spill is not None and self._k:
            self._keys.append((self._k, self._spill.put([b[:self._k] for b in self._buf])))
            self._k = 0

    def seal(self):
        """End the appending: spill the rows in memory and free the chunk buffer."""
        if self._spill is not None:
            self.flush()
            self._buf = None

    def chunks(self, names=None):
        """Yield the rows in order, a chunk at a time: a list of arrays per chunk.

        :param names: the columns to read (default: all), in that order.
        """
        cols = range(len(self.names)) if names is None else [self.names.index(x) for x in names]
        for _, key in self._keys:
            yield self._spill.get([key[i] for i in cols])
        for s in range(0, self._k, self.chunk):
            e = min(s + self.chunk, self._k)
            yield [self._buf[i][s:e] for i in cols]

    def arrays(self):
        """Return every row, ``{name: array}``; spilled rows are loaded and then kept in memory."""
        if self._keys:
            full = [np.empty((self.n,) + shape, dtype) for dtype, shape in self._specs]
            s = 0
            for m, key in self._keys:
                self._spill.get(key, out=[a[s:s + m] for a in full])
                s += m
            for a, b in zip(full, self._buf or ()):
                a[s:] = b[:self._k]
            self._buf, self._k, self._keys, self._spill = full, self.n, [], None
        if self._buf is None:
            return {name: np.empty((0,) + shape, dtype)
                    for name, (dtype, shape) in zip(self.names, self._specs)}
        return {name: b[:self._k] for name, b in zip(self.names, self._buf)}


class ObjectLog:
    """Picklable objects appended in order; with a spill, written to it every ``chunk`` items.

    :param spill: the ``Spill``, or None to keep every item in memory.
    :param chunk: items per spilled block, >= 1.
    """

    def __init__(self, spill=None, chunk=1024, items=()):
        if int(chunk) < 1:
            raise ValueError(f'chunk must be at least 1 item, got {chunk}')
        self._spill = spill
        self.chunk = int(chunk)
        self._keys = []
        self._items = list(items)
        self.n = len(self._items)

    def append(self, item):
        """Append one item."""
        self._items.append(item)
        self.n += 1
        if self._spill is not None and len(self._items) >= self.chunk:
            self._keys.append(self._spill.put_object(self._items))
            self._items = []

    def items(self):
        """Return every item as a list; spilled items are loaded and then kept in memory."""
        if self._keys:
            out = []
            for key in self._keys:
                out.extend(self._spill.get_object(key))
            out.extend(self._items)
            self._items, self._keys, self._spill = out, [], None
        return self._items


def reblock(batches, rows):
    """Yield the rows of ``batches`` in blocks of exactly ``rows`` rows (the last one shorter).

    The blocks depend only on the sequence of rows, not on how ``batches`` cut it, so a
    reduction over them (sums per block, added in order) gives the same floats either way.

    :param batches: an iterable of lists of equally long arrays (one list per batch, the same
        columns in each).
    :param rows: the block length, >= 1.
    """
    if int(rows) < 1:
        raise ValueError(f'rows must be at least 1, got {rows}')
    pend, have = [], 0
    for batch in batches:
        m = len(batch[0])
        if not m:
            continue
        pend.append(batch)
        have += m
        while have >= rows:
            cat = pend[0] if len(pend) == 1 else [np.concatenate(c) for c in zip(*pend)]
            yield [c[:rows] for c in cat]
            have -= rows
            pend = [[c[rows:] for c in cat]] if have else []
    if have:
        yield pend[0] if len(pend) == 1 else [np.concatenate(c) for c in zip(*pend)]
