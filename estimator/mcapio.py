"""Bulk reading of rosbag2 MCAP bags with numpy: the messages of a chunk at once.

rosbags' reader walks every record of a chunk in Python (about 15 us a message here); this
module reads a chunk's message offsets from its message index records, checks that the
records they point at tile the chunk (the gaps are walked record by record: they may only
hold schema or channel records), and gathers the messages of a channel with numpy. The
messages come in rosbags' order (log time, ties: chunk offset, then the order in the chunk),
with the same filters (only the messages inside the chunk index's time range).

``open_bag`` returns None for every bag it does not read exactly as rosbags' ``AnyReader``
would (sqlite3, several storage files, file or message compression, a summary without chunk
indexes, chunks that overlap in log time, a channel whose topic, type, encoding or QoS
differ from metadata.yaml, a message definition other than the Jazzy typestore's, a type
hash that does not match): the caller then reads the bag with rosbags. Corruption found
while reading (a bad chunk record, checksum or size) raises ``BagError`` like rosbags' path.
"""

from pathlib import Path
import struct
import zlib

import numpy as np
from numpy.lib.stride_tricks import as_strided
import yaml

from rosbags.rosbag2.storage_mcap import decompress  # rosbags' own: size and CRC checked
try:
    import zstandard
except ImportError:  # pragma: no cover - pinned (mcap's dependency): rosbags' path then
    zstandard = None

from estimator.bag import _MCAP_MSG_DTYPE, _one_line, BagError, TYPESTORE

MAGIC = b'\x89MCAP0\r\n'
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_CHUNK_HEAD = struct.Struct('<QQQI')  # start, end, uncompressed size, crc
_CHUNK_INDEX = struct.Struct('<QQQQ')  # start, end, chunk offset, chunk length

# Message definitions already compared with the Jazzy typestore: (encoding, text) -> bool.
_DEFINITIONS_OK = {}


def rows_at(data, offsets, length):
    """Return the (n, length) uint8 copy of ``data[o:o + length]`` for each offset o.

    :param data: 1-D uint8 array.
    :param offsets: (n,) int offsets, each with ``o + length <= len(data)``.
    :param length: bytes per row.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(offsets) and (offsets.min() < 0 or offsets.max() + length > len(data)):
        raise ValueError('rows_at: a row runs past the end of the data')
    if length == 0 or len(data) < length:
        return np.zeros((len(offsets), length), dtype=np.uint8)
    # A view with one row starting at every byte: indexing it copies whole rows at once.
    windows = as_strided(data, shape=(len(data) - length + 1, length),
                         strides=(data.strides[0], data.strides[0]), writeable=False)
    return windows[offsets]


def decompress_chunk(data, compression, size, crc):
    """Return the records of a chunk: ``rosbags.rosbag2.storage_mcap.decompress``'s result.

    A zstd chunk of one frame is decompressed with zstandard, which allocates its output once
    from the frame's content size (a fifth of the CPU time of rosbags' decompressor, which
    grows its output block by block); anything else, or a result that fails the checks
    (size, CRC: corruption, several frames), goes to rosbags' ``decompress``, which gives
    its result or raises its error.

    :param data: the compressed bytes of the chunk record.
    :param compression: the chunk's compression ('', 'zstd', 'lz4').
    :param size: the uncompressed size the chunk record states, bytes.
    :param crc: the CRC32 of the uncompressed records (0: none).
    """
    if compression == 'zstd' and zstandard is not None:
        try:
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError:
            raw = None
        if raw is not None and len(raw) == size and (not crc or zlib.crc32(raw) == crc):
            return raw
    return decompress(data, compression, size, crc)


def _string(buf, pos):
    n = _U32.unpack_from(buf, pos)[0]
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _jazzy_definition(name, encoding, text):
    """Return True when a stored definition of ``name`` is the Jazzy typestore's."""
    key = (name, encoding, text)
    ok = _DEFINITIONS_OK.get(key)
    if ok is None:
        from rosbags.typesys import get_types_from_msg
        try:
            typs = get_types_from_msg(text, name) if encoding == 'ros2msg' else None
            ok = bool(typs) and all(TYPESTORE.fielddefs.get(n) == d for n, d in typs.items())
        except Exception:  # noqa: B902 - a definition rosbags cannot parse: not ours
            ok = False
        if len(_DEFINITIONS_OK) > 64:
            _DEFINITIONS_OK.clear()
        _DEFINITIONS_OK[key] = ok
    return ok


class McapBag:
    """An open MCAP bag for bulk reading (see ``open_bag``); use as a context manager.

    :param path: the bag folder.
    :param meta: its parsed metadata.yaml ``rosbag2_bagfile_information``.
    :param file: the open MCAP file.
    """

    def __init__(self, path, meta, file):
        self.path = path
        self.meta = meta
        self.file = file
        self.topics = {}
        for x in meta['topics_with_message_count']:
            tm = x['topic_metadata']
            typ, count = self.topics.get(tm['name'], (tm['type'], 0))
            self.topics[tm['name']] = (typ, count + int(x['message_count']))
        self.custom_data = dict(meta.get('custom_data') or {})
        self.schemas, self.channels, self.chunks = {}, {}, []

    def __enter__(self):
        """Return the bag."""
        return self

    def __exit__(self, *exc):
        """Close the file."""
        self.file.close()
        return False

    def info(self):
        """Return ``bag.bag_info``'s dictionary of this bag (from metadata.yaml)."""
        duration = int(self.meta['duration']['nanoseconds'])
        start = int(self.meta['starting_time']['nanoseconds_since_epoch'])
        count = int(self.meta['message_count'])
        return {'topics': dict(self.topics), 'custom_data': dict(self.custom_data),
                'start_ns': start if count else 2**63 - 1,
                'end_ns': start + duration + 1 if count else 0, 'message_count': count}

    # --- the summary ---------------------------------------------------------------------

    def _read_summary(self):
        """Parse header, footer and summary; return False when rosbags must read the bag."""
        f = self.file
        head = f.read(9)
        if head[:8] != MAGIC or head[8:9] != b'\x01':
            return False
        n = _U64.unpack(f.read(8))[0]
        profile, _ = _string(f.read(n), 0)
        if profile != 'ros2':
            return False
        data_start = 17 + n
        size = f.seek(0, 2)
        if size < data_start + 37:
            return False
        f.seek(size - 37)
        foot = f.read(37)
        if foot[-8:] != MAGIC or foot[:9] != b'\x02\x14' + bytes(7):
            return False
        summary_start = _U64.unpack_from(foot, 9)[0]
        if not data_start <= summary_start <= size - 37 or summary_start == 0:
            return False
        f.seek(summary_start)
        buf = f.read(size - 37 - summary_start)
        pos = 0
        while pos + 9 <= len(buf):
            op = buf[pos]
            n = _U64.unpack_from(buf, pos + 1)[0]
            rec = memoryview(buf)[pos + 9:pos + 9 + n]
            pos += 9 + n
            if op in (0x02, 0x0E):
                break
            if len(rec) != n:
                return False
            if op == 0x03:
                sid = _U16.unpack_from(rec, 0)[0]
                name, p = _string(rec, 2)
                enc, p = _string(rec, p)
                text, _ = _string(rec, p)
                self.schemas[sid] = (name, enc, text)
            elif op == 0x04:
                cid, sid = struct.unpack_from('<HH', rec, 0)
                topic, p = _string(rec, 4)
                enc, p = _string(rec, p)
                meta = {}
                end = p + 4 + _U32.unpack_from(rec, p)[0]
                p += 4
                while p < end:
                    k, p = _string(rec, p)
                    v, p = _string(rec, p)
                    meta[k] = v
                self.channels[cid] = (topic, sid, enc, meta)
            elif op == 0x08:
                start, end, offset, length = _CHUNK_INDEX.unpack_from(rec, 0)
                m = _U32.unpack_from(rec, 32)[0]
                index = dict(struct.iter_unpack('<HQ', rec[36:36 + m]))
                p = 36 + m
                index_len = _U64.unpack_from(rec, p)[0]
                compression, p = _string(rec, p + 8)
                self.chunks.append((offset, start, end, length, index_len, index, compression))
        return bool(self.chunks)

    def _consistent(self):
        """Return True when rosbags' AnyReader would read the bag's channels as we do."""
        meta_topics = {}
        for x in self.meta['topics_with_message_count']:
            tm = x['topic_metadata']
            if tm.get('serialization_format') != 'cdr' or tm['name'] in meta_topics:
                return False
            meta_topics[tm['name']] = tm
        seen = set()
        for topic, sid, enc, cmeta in self.channels.values():
            tm = meta_topics.get(topic)
            schema = self.schemas.get(sid)
            if tm is None or schema is None or topic in seen or enc != 'cdr' \
                    or schema[0] != tm['type']:
                return False
            seen.add(topic)
            if not _jazzy_definition(*schema):
                return False
            qos = tm.get('offered_qos_profiles', [])
            stored = cmeta.get('offered_qos_profiles', '')
            if (stored if isinstance(qos, str) else yaml.load(
                    stored or '[]', Loader=yaml.CSafeLoader)) != qos:
                return False
            digest = tm.get('type_description_hash', '')
            if digest and TYPESTORE.hash_rihs01(tm['type']) != digest:
                return False
        return seen == set(meta_topics)

    # --- messages ------------------------------------------------------------------------

    def channel_ids(self, topics):
        """Return ``{channel id: topic}`` of the named topics."""
        want = set(topics)
        return {cid: c[0] for cid, c in self.channels.items() if c[0] in want}

    def plan(self, topics):
        """Return the chunks to read for ``topics`` in order, or None when they overlap.

        rosbags merges its chunks by (log time, chunk offset); chunks that do not overlap in
        log time are simply read one after the other.
        """
        cids = self.channel_ids(topics)
        chunks = sorted(self.chunks)
        out, last_end = [], None
        for c in chunks:
            offset, start, end, length, index_len, index, _ = c
            bounds = sorted(index.values()) + [offset + length + index_len]
            count = {cid: b - a - 15 for cid, a, b in
                     ((cid, a, bounds[bounds.index(a) + 1]) for cid, a in index.items())}
            if not any(count.get(cid, 0) for cid in cids):
                continue  # rosbags skips a chunk without messages of the topics
            if last_end is not None and start < last_end:
                return None
            last_end = end
            out.append(c)
        return out

    def _corrupt(self, why):
        return BagError(f'{self.path}: corrupt or truncated bag: {why}')

    def read_chunk(self, chunk, cids):
        """Return the messages of ``cids`` in one chunk, in rosbags' order.

        :returns: ``(log_ns (n,) int64, channel (n,) int64, offset (n,), length (n,), data
            (uint8 array of the uncompressed chunk))``: message ``i``'s CDR bytes are
            ``data[offset[i]:offset[i] + length[i]]``.
        :raises BagError: on a chunk that does not read back (size, checksum, records).
        """
        offset, start, end, length, index_len, index, _ = chunk
        f = self.file
        f.seek(offset)
        buf = f.read(length + index_len)
        if len(buf) != length + index_len:
            raise self._corrupt(f'Truncated record at offset {offset}.')
        if buf[0] != 0x06 or _U64.unpack_from(buf, 1)[0] != length - 9:
            raise self._corrupt(f'Invalid chunk record at offset {offset}.')
        _, _, usize, crc = _CHUNK_HEAD.unpack_from(buf, 9)
        compression, p = _string(buf, 37)
        csize = _U64.unpack_from(buf, p)[0]
        if p + 8 + csize > length:
            raise self._corrupt('Compressed data exceeds its chunk record boundary.')
        try:  # checks the compression, the size and the CRC as rosbags' reader does
            raw = decompress_chunk(buf[p + 8:p + 8 + csize], compression, usize, crc)
        except Exception as err:  # noqa: B902 - any decompressor failure is corruption
            raise self._corrupt(_one_line(err)) from None
        data = np.frombuffer(raw, dtype=np.uint8)
        offs = self._message_offsets(buf, offset, length, index)
        head = None if offs is None else self._tiles(raw, offs)
        if head is None:
            offs = self._walk(raw, 0, len(raw), every=True)
            if offs is None:
                raise self._corrupt(f'Invalid records in the chunk at offset {offset}.')
            head = rows_at(data, offs, 31)
        rec = head.view(_MCAP_MSG_DTYPE).reshape(-1)  # the fields as views of the rows
        lens = rec['len'].astype(np.int64)
        chan = rec['channel'].astype(np.int64)
        log = rec['log'].astype(np.int64)
        wanted = np.zeros(2**16, dtype=bool)  # channel ids are uint16
        wanted[list(cids)] = True
        keep = wanted[chan] & (log >= start) & (log <= end)
        order = np.flatnonzero(keep)
        order = order[np.argsort(log[order], kind='stable')]
        return log[order], chan[order], offs[order] + 31, lens[order] - 22, data

    def _message_offsets(self, buf, offset, length, index):
        """Return the sorted message offsets of a chunk's message index records, or None."""
        parts = []
        for cid, pos in index.items():
            p = pos - offset
            if p < length or p + 15 > len(buf) or buf[p] != 0x07:
                return None
            n_rec = _U64.unpack_from(buf, p + 1)[0]
            got_cid, n_bytes = struct.unpack_from('<HI', buf, p + 9)
            if got_cid != cid or n_bytes % 16 or n_bytes + 6 != n_rec \
                    or p + 15 + n_bytes > len(buf):
                return None
            parts.append(np.frombuffer(buf, dtype='<u8', count=n_bytes // 8,
                                       offset=p + 15)[1::2])
        offs = np.concatenate(parts) if parts else np.empty(0, dtype=np.uint64)
        return np.sort(offs.astype(np.int64))

    def _tiles(self, raw, offs):
        """Return the (n, 31) record heads at ``offs`` when they and the gaps tile the chunk.

        A gap between message records may only hold other records (walked one by one): a
        message record found there means the index missed it (then None).
        """
        n = len(raw)
        if len(offs) and (offs[0] < 0 or offs[-1] + 31 > n):
            return None
        head = rows_at(np.frombuffer(raw, dtype=np.uint8), offs, 31)
        if len(offs):
            lens = head.view(_MCAP_MSG_DTYPE).reshape(-1)['len']
            ends = offs + 9 + lens.astype(np.int64)
            if np.any(head[:, 0] != 0x05) or np.any(lens < 22) or ends[-1] > n:
                return None
            starts = np.concatenate(([0], ends))
            stops = np.concatenate((offs, [n]))
        else:
            starts, stops = np.array([0]), np.array([n])
        if np.any(stops < starts):
            return None
        for a, b in zip(*(x[np.flatnonzero(stops != starts)].tolist()
                          for x in (starts, stops))):
            if self._walk(raw, a, b, every=False) is None:
                return None
        return head

    @staticmethod
    def _walk(raw, a, b, every):
        """Walk the records of ``raw[a:b]``; return the message offsets, or None.

        ``every``: collect the message records; else a message record is an error (None).
        """
        out = []
        while a < b:
            if a + 9 > b:
                return None
            op = raw[a]
            n = _U64.unpack_from(raw, a + 1)[0]
            if op == 0x05:
                if not every or n < 22:
                    return None
                out.append(a)
            a += 9 + n
        return np.asarray(out, dtype=np.int64) if a == b else None


def open_bag(path):
    """Open a bag for bulk reading; return a ``McapBag``, or None when rosbags must read it.

    :param path: the bag folder.
    """
    path = Path(path)
    try:
        meta = yaml.load((path / 'metadata.yaml').read_text(), Loader=yaml.CSafeLoader)
        meta = meta['rosbag2_bagfile_information']
        files = meta['relative_file_paths']
        if int(meta['version']) > 9 or meta['storage_identifier'] != 'mcap' \
                or len(files) != 1 or str(meta.get('compression_mode') or '').lower() \
                not in ('', 'none'):
            return None
        file = (path / Path(files[0]).name).open('rb')
    except Exception:  # noqa: B902 - anything unusual: rosbags reads it (and says why)
        return None
    bag = McapBag(path, meta, file)
    try:
        if bag._read_summary() and bag._consistent():
            return bag
    except Exception:  # noqa: B902 - a summary we cannot parse: rosbags decides
        pass
    file.close()
    return None
