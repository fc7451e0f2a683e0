"""Reading and writing rosbag2 bags (MCAP or sqlite3) with the ROS 2 Jazzy message types.

Writing: ``BagWriter`` (a context manager) writes to a temporary sibling folder and renames
the finished bag to its path only when the ``with`` block ends without an exception, so a
failed write never leaves a half bag under the requested name. MCAP bags get zstd chunk
compression by default (rosbags' ``storage`` compression mode: the chunks are compressed
inside the MCAP file, which every MCAP reader understands).

Reading: ``open_reader`` / ``iter_messages`` (any rosbag2 bag, MCAP or sqlite3, through
``rosbags.highlevel.AnyReader`` with the Jazzy typestore as default) and
``read_topic_arrays`` (numpy arrays of the common sensor topics). Every failure to read a
bag (missing path, not a bag, truncated or corrupt file) raises ``BagError`` with a one-line
message.

Filter inputs: ``load_arrays`` (a bag's IMU and magnetometer messages in the replay's order as
the arrays of the filter's events, with the ground truth; ``BagArrays``).

Message builders (``imu_msg``, ``mag_msg``, ``pose_msg``) make rosbags message objects, which
have the same field names as the rclpy ones. Stamps are int nanoseconds.
"""

from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
import functools
import io
import json
import os
from pathlib import Path
import re
import shutil
import struct
import threading

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import get_typestore, Stores
import yaml

from estimator import interrupt
# The CDR layouts without rosbags (the live node uses them too), re-exported here.
from estimator.cdr import (  # noqa: F401 - re-exported
    _header_block, _n_values, CDR_LE, decode_one, encode_stamped, FLAT_FIELDS, IMU, MAG, POSE)

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
COMPRESSIONS = ('auto', 'none', 'zstd')
METADATA_VERSION = 9

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = TYPESTORE.types


class BagError(ValueError):
    """A bag could not be read or written; the message is one line naming the path."""


def _one_line(err):
    """Return an exception's message on one line."""
    text = ' '.join(str(a) for a in getattr(err, 'args', ()) if a is not None) or repr(err)
    return ' '.join(text.split())


# --- message builders -----------------------------------------------------------------------

def split_stamp(stamp_ns):
    """Return ``(sec, nanosec)`` of a stamp in int nanoseconds (sec may be negative).

    :param stamp_ns: time in ns, int.
    """
    stamp_ns = int(stamp_ns)
    return stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000


def stamp_to_ns(stamp):
    """Return a ``builtin_interfaces/Time`` (anything with sec, nanosec) as int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp_ns, frame_id):
    """Return a ``std_msgs/Header``.

    :param stamp_ns: header stamp in ns, int.
    :param frame_id: frame name, str.
    """
    sec, nanosec = split_stamp(stamp_ns)
    return _T['std_msgs/msg/Header'](
        stamp=_T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        frame_id=str(frame_id))


def _vector3(v, name):
    v = np.asarray(v, dtype=float).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f'{name} must have 3 elements, got shape {v.shape}')
    return _T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q, name):
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f'{name} must have 4 elements (x, y, z, w), got shape {q.shape}')
    return _T['geometry_msgs/msg/Quaternion'](
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _cov(c, name, unknown=False):
    if c is None:
        out = np.zeros(9)
        if unknown:
            out[0] = -1.0
        return out
    c = np.asarray(c, dtype=np.float64)
    if c.size != 9:
        raise ValueError(f'{name} must have 9 elements (3x3 row-major), got shape {c.shape}')
    return c.reshape(9).copy()


def imu_msg(stamp_ns, frame_id, gyro, accel, orientation=None, orientation_cov=None,
            gyro_cov=None, accel_cov=None):
    """Return a ``sensor_msgs/Imu`` message.

    :param stamp_ns: header stamp in ns, int.
    :param frame_id: sensor frame, e.g. ``imu_link``.
    :param gyro: angular velocity in rad/s, body (sensor) axes, shape (3,).
    :param accel: specific force in m/s^2, body axes, shape (3,); +g upwards at rest.
    :param orientation: x, y, z, w, or None for no orientation (then the field holds the
        identity and ``orientation_covariance[0] = -1``, the ROS marker for "no estimate").
    :param orientation_cov: 9 values in rad^2, or None (zeros = unknown when an orientation
        is given).
    :param gyro_cov: 9 values in (rad/s)^2, or None (zeros = unknown).
    :param accel_cov: 9 values in (m/s^2)^2, or None (zeros = unknown).
    """
    if orientation is None:
        q = _quaternion([0.0, 0.0, 0.0, 1.0], 'orientation')
        ocov = _cov(None, 'orientation_cov', unknown=True)
        if orientation_cov is not None:
            raise ValueError('orientation_cov given without orientation')
    else:
        q = _quaternion(orientation, 'orientation')
        ocov = _cov(orientation_cov, 'orientation_cov')
    return _T[IMU](
        header=header(stamp_ns, frame_id), orientation=q, orientation_covariance=ocov,
        angular_velocity=_vector3(gyro, 'gyro'), angular_velocity_covariance=_cov(
            gyro_cov, 'gyro_cov'),
        linear_acceleration=_vector3(accel, 'accel'),
        linear_acceleration_covariance=_cov(accel_cov, 'accel_cov'))


def mag_msg(stamp_ns, frame_id, mag, mag_cov=None):
    """Return a ``sensor_msgs/MagneticField`` message.

    :param stamp_ns: header stamp in ns, int.
    :param frame_id: sensor frame, e.g. ``imu_link``.
    :param mag: magnetic field in tesla, body axes, shape (3,).
    :param mag_cov: 9 values in T^2, or None (zeros = unknown).
    """
    return _T[MAG](header=header(stamp_ns, frame_id), magnetic_field=_vector3(mag, 'mag'),
                   magnetic_field_covariance=_cov(mag_cov, 'mag_cov'))


def pose_msg(stamp_ns, frame_id, q_xyzw, position=None):
    """Return a ``geometry_msgs/PoseStamped`` message.

    :param stamp_ns: header stamp in ns, int.
    :param frame_id: the frame the pose is expressed in (the world frame, e.g. ``world``).
    :param q_xyzw: orientation of the body in ``frame_id``, x, y, z, w, shape (4,).
    :param position: position in m, shape (3,), or None for the origin.
    """
    p = _vector3([0.0, 0.0, 0.0] if position is None else position, 'position')
    pose = _T['geometry_msgs/msg/Pose'](
        position=_T['geometry_msgs/msg/Point'](x=p.x, y=p.y, z=p.z),
        orientation=_quaternion(q_xyzw, 'q_xyzw'))
    return _T[POSE](header=header(stamp_ns, frame_id), pose=pose)


def serialize(msg, msgtype=None):
    """Return the CDR bytes of a rosbags message object.

    :param msg: message object of the Jazzy typestore.
    :param msgtype: e.g. ``sensor_msgs/msg/Imu``; default: the message's own type.
    """
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype or msg.__msgtype__))


def deserialize(raw, msgtype):
    """Return the message object of CDR bytes.

    :param raw: CDR bytes.
    :param msgtype: e.g. ``sensor_msgs/msg/Imu``.
    :raises BagError: on bytes that do not decode as ``msgtype``.
    """
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as err:  # noqa: B902 - any decoder failure is a corrupt message
        raise BagError(f'cannot decode a {msgtype} message: {_one_line(err)}') from None


# --- writing --------------------------------------------------------------------------------

_YAML_SWAP = threading.Lock()
# write_raw_many / write_tables close their chunk once it holds more than this (uncompressed).
MCAP_CHUNK_BYTES = 2**20
# An MCAP message record: opcode, record length, channel id, sequence, log and publish time.
_MCAP_MSG_DTYPE = np.dtype([('op', 'u1'), ('len', '<u8'), ('channel', '<u2'), ('seq', '<u4'),
                            ('log', '<u8'), ('pub', '<u8')])


def _fast_mcap_ok(writer, storage):
    """Return True when ``write_raw_many`` may write MCAP chunks into rosbags' file itself."""
    return (type(storage).__name__ == 'McapWriter'
            and writer.compression_mode != CompressionMode.MESSAGE
            and all(hasattr(storage, a) for a in (
                'chunk', 'channel_stats', 'close_chunk', 'message_start_time',
                'message_end_time', 'bio', 'chunks', 'compressor', 'compression'))
            and all(hasattr(writer, a) for a in ('counts', 'min_timestamp', 'max_timestamp'))
            and all(hasattr(storage.chunk, a) for a in (
                'bio', 'msgs', 'message_start_time', 'message_end_time')))


class _QuotedDumper(yaml.CSafeDumper):
    """libyaml's safe dumper; a string is plain only when it reads as one in YAML 1.1 and 1.2.

    That is a name (letters, digits, ``_ . / -``, not starting with a digit, ``.`` or ``-``)
    other than the words either version reads as a boolean or null; every other string is
    single-quoted.
    """


_PLAIN = re.compile(r'[A-Za-z_/][A-Za-z0-9_./-]*\Z')
_SPECIAL = {'y', 'n', 'yes', 'no', 'on', 'off', 'true', 'false', 'null'}


def _represent_str(dumper, text):
    plain = _PLAIN.match(text) and text.lower() not in _SPECIAL
    return dumper.represent_scalar('tag:yaml.org,2002:str', text,
                                   style=None if plain else "'")


_QuotedDumper.add_representer(str, _represent_str)


class _LibYaml:
    """ruamel's ``YAML(typ='safe')`` dump, as rosbags' ``Writer.close`` uses it, on libyaml.

    rosbags dumps metadata.yaml twice with ruamel's pure-Python emitter (a tenth of a
    second for a replay's metadata); libyaml writes the same data (tested) in a
    millisecond.
    """

    def __init__(self, typ='safe', **_):
        self.default_flow_style = False

    def dump(self, data, stream):
        stream.write(yaml.dump(data, Dumper=_QuotedDumper, allow_unicode=True, sort_keys=True,
                               default_flow_style=self.default_flow_style))


@contextmanager
def _metadata_on_libyaml():
    """Have rosbags' ``Writer`` dump its YAML (metadata, QoS) with ``_LibYaml`` meanwhile."""
    from rosbags.rosbag2 import writer as rosbags_writer
    with _YAML_SWAP:
        saved = getattr(rosbags_writer, 'YAML', None)
        if saved is None:  # another rosbags: leave it alone
            yield
            return
        rosbags_writer.YAML = _LibYaml
        try:
            yield
        finally:
            rosbags_writer.YAML = saved


def _zstd_fast(data):
    """Return zstd level 1 of ``data`` (the default level 3 takes 1.7x the time, 4 % smaller).

    The bytes of the zstd module rosbags compresses with (the standard library's or
    backports.zstd); with a reused zstandard compressor when zstandard wraps the same libzstd
    version (the same bytes: one library, the same parameters), which keeps its context's
    memory from one chunk to the next instead of allocating it per call.
    """
    comp = _zstd_compressor()
    if comp is None:
        from rosbags.rosbag2.storage_mcap import zstd
        return zstd.compress(data, level=1)
    try:
        return comp.compress(data)
    finally:
        with _ZSTD_LOCK:
            if len(_ZSTD_POOL) < 4:
                _ZSTD_POOL.append(comp)


_ZSTD_POOL = []  # idle zstandard level-1 compressors, for _zstd_fast
_ZSTD_LOCK = threading.Lock()


def _zstd_compressor():
    """Return an idle zstandard level-1 compressor, or None to use rosbags' zstd module."""
    with _ZSTD_LOCK:
        if _ZSTD_POOL:
            return _ZSTD_POOL.pop()
    if not _same_libzstd():
        return None
    import zstandard
    return zstandard.ZstdCompressor(level=1)


@functools.lru_cache(maxsize=None)
def _same_libzstd():
    """Return True when zstandard wraps the libzstd version of rosbags' zstd module."""
    try:
        import zstandard
        from rosbags.rosbag2.storage_mcap import zstd
        return tuple(zstandard.ZSTD_VERSION) == tuple(zstd.zstd_version_info)
    except (ImportError, AttributeError):  # no zstandard, or an unknown version
        return False


@functools.lru_cache(maxsize=None)
def _definition(msgtype):
    """Return ``(definition, RIHS01 hash)`` as rosbags' writer derives them (cached).

    :param msgtype: a message type of the Jazzy typestore, e.g. ``sensor_msgs/msg/Imu``.
    """
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0], TYPESTORE.hash_rihs01(msgtype)


def _split_pieces(pieces, n):
    """Return ``(head, rest)``: the pieces of the first ``n`` bytes and of the others."""
    for i, p in enumerate(pieces):
        if n < len(p):
            head = pieces[:i] + ([p[:n]] if n else [])
            return head, [p[n:]] + pieces[i + 1:]
        n -= len(p)
    return pieces, []


class BagWriter:
    """Write a rosbag2 bag (metadata version 9); use as a context manager.

    The bag is written under a temporary sibling folder of ``path``
    (``.<name>.partial-<pid>-<random>``, locked while open) and moved to ``path`` only when
    the ``with`` block ends without an exception; on an exception (``KeyboardInterrupt``
    included) the temporary folder is removed and nothing is left under ``path``. Stale
    temporary folders of ``path`` (left by a killed process) are removed on entry
    (``estimator.interrupt.remove_stale_partials``).

    :param path: the bag folder to create; it must not exist unless ``overwrite``.
    :param storage: ``mcap`` (default) or ``sqlite3``.
    :param compression: ``auto`` (zstd chunks for mcap, none for sqlite3), ``zstd`` (mcap
        only) or ``none``.
    :param custom_data: metadata.yaml ``custom_data``: {str: value}; non-string values are
        stored as JSON text.
    :param overwrite: replace an existing bag at ``path`` on successful close.
    """

    def __init__(self, path, storage='mcap', compression='auto', custom_data=None,
                 overwrite=False):
        self.path = Path(path)
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {", ".join(STORAGES)}, got {storage!r}')
        if compression not in COMPRESSIONS:
            raise ValueError(
                f'compression must be one of {", ".join(COMPRESSIONS)}, got {compression!r}')
        if compression == 'zstd' and storage != 'mcap':
            raise ValueError('zstd compression is supported for mcap storage only')
        if self.path.name in ('', '.', '..'):
            raise ValueError(f'bag path must name a folder, got {str(path)!r}')
        self.storage = storage
        self.compression = 'zstd' if (compression == 'auto' and storage == 'mcap') \
            else compression
        self.overwrite = bool(overwrite)
        self._writer = None
        self._tmpdir = None
        self._partial = None
        self._connections = {}
        self._pend = None  # the MCAP chunk write_raw_many / write_tables are filling
        self._queued = []  # closed chunks (compressing) not yet written, in order
        self._pool = None  # the thread that compresses them
        self._buffers = [None, None]  # the closed chunks' records, reused (_join)
        self._joined = 0
        self.custom_data = {}
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)

    def set_custom_data(self, key, value):
        """Set one metadata ``custom_data`` entry (non-strings are stored as JSON)."""
        if not isinstance(key, str):
            raise ValueError(f'custom_data keys must be strings, got {key!r}')
        self.custom_data[key] = value if isinstance(value, str) else json.dumps(value)
        if self._writer is not None:
            self._writer.set_custom_data(key, self.custom_data[key])

    def __enter__(self):
        """Open the temporary bag."""
        if self.path.exists() and not self.overwrite:
            raise BagError(f'{self.path} exists already; not overwriting')
        parent = self.path.parent
        parent.mkdir(parents=True, exist_ok=True)
        interrupt.remove_stale_partials(self.path)
        self._partial = interrupt.Partial(self.path, folder=True)
        self._tmpdir = self._partial.path
        writer = Writer(self._tmpdir / self.path.name, version=METADATA_VERSION,
                        storage_plugin=STORAGES[self.storage])
        if self.compression == 'zstd':
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            writer.open()
        except BaseException:
            self._partial.remove()
            raise
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        self._writer = writer
        return self

    def add_topic(self, topic, msgtype):
        """Register ``topic`` with message type ``msgtype`` (e.g. ``sensor_msgs/msg/Imu``)."""
        if self._writer is None:
            raise BagError('BagWriter is not open; use it in a with block')
        if topic in self._connections:
            raise ValueError(f'topic {topic} was added already')
        if msgtype not in _T:
            raise ValueError(f'unknown message type {msgtype!r} (not in the Jazzy typestore)')
        self._flush()  # the channel record goes after the records written so far
        msgdef, rihs01 = _definition(msgtype)
        with _metadata_on_libyaml():  # it dumps the (empty) QoS list as YAML
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, msgdef=msgdef, rihs01=rihs01)

    def write(self, topic, stamp_ns, msg):
        """Write one message.

        :param topic: a topic added with ``add_topic``.
        :param stamp_ns: log time in ns, int (the bundled bags use the header stamp).
        :param msg: a message object of the topic's type, or its CDR bytes.
        """
        conn = self._connections.get(topic)
        if conn is None:
            raise ValueError(f'topic {topic} was not added; call add_topic first')
        data = msg if isinstance(msg, (bytes, bytearray, memoryview)) \
            else TYPESTORE.serialize_cdr(msg, conn.msgtype)
        self._flush()  # the records of write_tables first
        self._writer.write(conn, int(stamp_ns), data)

    def write_raw_many(self, items):
        """Write many messages of CDR bytes, in the given order.

        Same bag as ``write`` called per item. For MCAP storage the records go to chunks
        this writer assembles and indexes itself with numpy (``write_tables``); anything else
        goes through ``write``.

        :param items: iterable of ``(topic, log_time_ns int, CDR bytes)``.
        """
        if self._writer is None:
            raise BagError('BagWriter is not open; use it in a with block')
        if not self._fast_ok():
            for topic, t, data in items:
                self.write(topic, t, data)
            return
        items = items if isinstance(items, list) else list(items)
        if not items:
            return
        cids = np.array([self._cid(topic) for topic, _, _ in items], dtype=np.int64)
        ts = np.array([int(t) for _, t, _ in items], dtype=np.int64)
        datas = [d for _, _, d in items]
        sizes = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas)) + 31
        heads = self._heads(cids, ts, sizes - 31).tobytes()
        pieces = []
        for i, d in enumerate(datas):
            pieces.append(heads[31 * i:31 * i + 31])
            pieces.append(d)
        self._append(pieces, cids, ts, np.cumsum(sizes) - sizes)

    def write_tables(self, tables, before=()):
        """Write messages given as tables of equal-length CDR rows, row by row.

        Row j of every table is written before row j + 1 of any, in the order of ``tables``:
        the same bag as ``write_raw_many`` of ``[(topic_0, log_0[0], rows_0[0]), (topic_1,
        ...), ...]``, with the items of ``before`` in between.

        :param tables: list of ``(topic, log times (m,) int ns, rows (m, L) uint8)``, the same
            m for all; L, the message length, may differ between tables.
        :param before: ``[(j, topic, log_time_ns int, CDR bytes)]`` in order of j: messages
            written before row j (j >= m: after the last row).
        """
        if self._writer is None:
            raise BagError('BagWriter is not open; use it in a with block')
        m = len(tables[0][1]) if tables else 0
        if any(len(t) != m or r.shape[0] != m for _, t, r in tables):
            raise ValueError('write_tables needs the same number of rows in every table')
        if any(b[0] < a[0] for a, b in zip(before, before[1:])):
            raise ValueError('write_tables: the items of before must be in order of row')
        if not self._fast_ok() or not m:
            items, d = [], 0
            for j in range(m):
                while d < len(before) and before[d][0] <= j:
                    items.append(before[d][1:])
                    d += 1
                items.extend((topic, int(t[j]), r[j].tobytes()) for topic, t, r in tables)
            self.write_raw_many(items + [b[1:] for b in before[d:]])
            return
        widths = [31 + r.shape[1] for _, _, r in tables]
        k, row_w = len(tables), sum(widths)
        block = np.empty((m, row_w), dtype=np.uint8)
        cids = np.empty((m, k), dtype=np.int64)
        logs = np.empty((m, k), dtype=np.int64)
        col = 0
        for i, (topic, t, rows) in enumerate(tables):
            cids[:, i] = self._cid(topic)
            logs[:, i] = t
            head = self._heads(cids[:1, i], logs[:1, i], [rows.shape[1]])
            block[:, col:col + 15] = head.view(np.uint8)[:15]  # op, length, channel, seq
            times = block[:, col + 15:col + 31].view('<u8')  # log and publish time
            times[:, 0] = logs[:, i]
            times[:, 1] = logs[:, i]
            block[:, col + 31:col + widths[i]] = rows
            col += widths[i]
        offs = (np.arange(m, dtype=np.int64) * row_w)[:, None] + np.cumsum([0] + widths[:-1])
        cids, logs, offs = cids.reshape(-1), logs.reshape(-1), offs.reshape(-1)
        blob = memoryview(block).cast('B')  # no copy: the chunk joins the pieces
        if not before:
            self._append([blob], cids, logs, offs)
            return
        # Weave the other messages in between the rows: record j of ``before`` goes before
        # row d_rows[j], after the ones before it; the rows after it move by its size.
        d_rows = np.minimum(np.array([int(b[0]) for b in before], dtype=np.int64), m)
        d_cids = [self._cid(b[1]) for b in before]
        d_logs = [int(b[2]) for b in before]
        datas = [b[3] for b in before]
        d_lens = np.array([len(d) for d in datas], dtype=np.int64)
        heads = self._heads(d_cids, d_logs, d_lens).tobytes()
        ends = np.cumsum(d_lens + 31)
        extra = np.concatenate(([0], ends))  # bytes woven in before the first j records
        d_offs = d_rows * row_w + extra[:-1]
        offs += np.repeat(extra[np.searchsorted(d_rows, np.arange(m), side='right')], k)
        at = d_rows * k
        cids, logs, offs = (np.insert(a, at, v) for a, v in (
            (cids, d_cids), (logs, d_logs), (offs, d_offs)))
        pieces, row = [], 0
        for j, (r, data) in enumerate(zip(d_rows.tolist(), datas)):
            if r > row:
                pieces.append(blob[row * row_w:r * row_w])
                row = r
            pieces += [heads[31 * j:31 * j + 31], data]
        if row < m:
            pieces.append(blob[row * row_w:])
        self._append(pieces, cids, logs, offs)

    # --- the MCAP chunks of write_raw_many / write_tables ---------------------------------

    def _fast_ok(self):
        """Return True when the records may go to this writer's own MCAP chunks."""
        return _fast_mcap_ok(self._writer, getattr(self._writer, 'storage', None))

    def _cid(self, topic):
        conn = self._connections.get(topic)
        if conn is None:
            raise ValueError(f'topic {topic} was not added; call add_topic first')
        return conn.id

    @staticmethod
    def _heads(cids, logs, data_lens):
        """Return the (n,) MCAP message record headers (publish time = log time, seq 0)."""
        heads = np.zeros(len(cids), dtype=_MCAP_MSG_DTYPE)
        heads['op'] = 0x05
        heads['len'] = np.asarray(data_lens, dtype=np.int64) + 22
        heads['channel'] = cids
        heads['log'] = logs
        heads['pub'] = logs
        return heads

    def _append(self, pieces, cids, logs, offsets):
        """Add message records (their channels, log times and offsets in the pieces).

        :param pieces: a list of bytes-like objects (1-D, of bytes): the records, concatenated.
        """
        storage = self._writer.storage
        if self._pend is None:
            self._pend = [[], 0, [], [], []]  # pieces, size, channels, log times, offsets
            chunk = storage.chunk
            if chunk.bio.tell() and any(chunk.msgs.values()):
                storage.close_chunk()  # messages written one by one: rosbags' own chunk
            elif chunk.bio.tell():  # schema and channel records: they open our chunk
                self._pend[0].append(chunk.bio.getvalue())
                self._pend[1] = chunk.bio.tell()
                storage.chunk = type(chunk)(2**63 - 1, 0, io.BytesIO(), defaultdict(list))
        pend = self._pend
        offsets = np.asarray(offsets, dtype=np.int64)
        size = sum(map(len, pieces))
        # rosbags closes a chunk after the first message that takes it past 1 MiB: so do we
        # (the same file as ``write`` per message).
        ends = pend[1] + np.append(offsets[1:], size)
        over = np.flatnonzero(ends > MCAP_CHUNK_BYTES)
        if len(over):
            cut = int(over[0]) + 1
            split = int(ends[cut - 1] - pend[1])
            pieces, rest = _split_pieces(pieces, split)
            tail = (rest, cids[cut:], logs[cut:], offsets[cut:] - split)
            cids, logs, offsets, size = cids[:cut], logs[:cut], offsets[:cut], split
        pend[0].extend(pieces)
        pend[2].append(cids)
        pend[3].append(logs)
        pend[4].append(offsets + pend[1])
        pend[1] += size
        if len(over):
            self._close_chunk()
            if len(tail[1]):
                self._append(*tail)

    def _close_chunk(self):
        """Close the pending chunk: compress it (in the writer's thread) and queue its write.

        The chunk, its message indexes and its chunk index entry are written in order once
        compressed (``_write_chunks``): at most one chunk waits while the next one fills.
        """
        pend, self._pend = self._pend, None
        if pend is None:
            return
        storage = self._writer.storage
        if not pend[2]:  # schema and channel records only: back to rosbags' chunk
            storage.chunk.bio.write(b''.join(pend[0]))
            return
        cids, logs, offs = (np.concatenate(x) for x in pend[2:])
        if storage.compression == 'zstd':  # zstd releases the GIL: compress beside Python
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix='bag-zstd')
            data = self._join(pend[0])
            packed = self._pool.submit(_zstd_fast, data)
        else:
            data = b''.join(pend[0])
            packed = storage.compressor(data)
        self._queued.append((packed, len(data), cids, logs, offs))
        self._write_chunks(keep=1)

    def _join(self, pieces):
        """Return the concatenation of ``pieces`` (a memoryview) in a reused chunk buffer.

        The writer has two buffers, used by turns: a chunk's buffer is used again two chunks
        later, when its compression is done (``_close_chunk`` waits for the chunk before the
        last one), so the chunks' memory is not allocated and faulted in anew each time.
        """
        size = sum(map(len, pieces))
        k = self._joined % 2
        self._joined += 1
        buf = self._buffers[k]
        if buf is None or len(buf) < size:
            buf = self._buffers[k] = bytearray(max(size, MCAP_CHUNK_BYTES + 2**16))
        view = memoryview(buf)[:size]
        pos = 0
        for piece in pieces:
            n = len(piece)
            view[pos:pos + n] = piece
            pos += n
        return view

    def _write_chunks(self, keep=0):
        """Write the queued chunks in order, all but the last ``keep``."""
        while len(self._queued) > keep:
            packed, size, cids, logs, offs = self._queued.pop(0)
            self._write_chunk(packed if isinstance(packed, bytes) else packed.result(),
                              size, cids, logs, offs)

    def _write_chunk(self, packed, size, cids, logs, offs):
        """Write one chunk record (``size`` bytes before compression) and its indexes."""
        writer, storage = self._writer, self._writer.storage
        start, end = int(logs.min()), int(logs.max())
        comp = storage.compression.encode()
        bio = storage.bio
        chunk_start = bio.tell()
        head = struct.pack('<QQQI', start, end, size, 0) + struct.pack(
            '<I', len(comp)) + comp + struct.pack('<Q', len(packed))
        bio.write(b'\x06' + struct.pack('<Q', len(head) + len(packed)) + head)
        bio.write(packed)
        chunk_end = bio.tell()
        index = []
        # The message index of each channel: its (log time, offset) pairs in record order,
        # the channels in the order of their first message (rosbags' order).
        order = np.argsort(cids.astype(np.uint16), kind='stable')  # channel ids are uint16
        by_channel = cids[order]
        entries = np.empty((len(order), 2), dtype='<u8')
        entries[:, 0] = logs[order]
        entries[:, 1] = offs[order]
        cuts = (np.flatnonzero(by_channel[1:] != by_channel[:-1]) + 1).tolist()
        starts, stops = [0] + cuts, cuts + [len(order)]
        for _, a, b in sorted(zip(order[starts].tolist(), starts, stops)):
            cid = int(by_channel[a])
            index.append((cid, bio.tell(), b - a))
            n_bytes = 16 * (b - a)
            bio.write(b'\x07' + struct.pack('<QHI', 6 + n_bytes, cid, n_bytes))
            bio.write(entries[a:b])
        rec = io.BytesIO()
        rec.write(struct.pack('<QQQQI', start, end, chunk_start, chunk_end - chunk_start,
                              10 * len(index)))
        rec.write(b''.join(struct.pack('<HQ', cid, pos) for cid, pos, _ in index))
        rec.write(struct.pack('<Q', bio.tell() - chunk_end) + struct.pack('<I', len(comp))
                  + comp + struct.pack('<QQ', len(packed), size))
        storage.chunks.append(rec)
        for cid, _, count in index:
            storage.channel_stats[cid] += count
            writer.counts[cid] += count
        storage.message_start_time = min(storage.message_start_time, start)
        storage.message_end_time = max(storage.message_end_time, end)
        writer.min_timestamp = min(writer.min_timestamp, start)
        writer.max_timestamp = max(writer.max_timestamp, end)

    def _flush(self):
        """Close the pending chunk and write every queued one (before rosbags writes)."""
        self._close_chunk()
        self._write_chunks()

    def _stop_pool(self):
        pool, self._pool = self._pool, None
        self._queued = []
        if pool is not None:
            pool.shutdown(wait=True)

    def __exit__(self, exc_type, exc, tb):
        """Finish and move the bag into place, or remove everything on an exception."""
        writer, self._writer = self._writer, None
        tmpdir, self._tmpdir = self._tmpdir, None
        partial, self._partial = self._partial, None
        try:
            if exc_type is not None:
                self._stop_pool()
                writer.abort()
                return False
            self._writer = writer
            try:
                self._flush()
            finally:
                self._writer = None
                self._stop_pool()
            with _metadata_on_libyaml():
                writer.close()
            with interrupt.signals_deferred():  # SIGINT/SIGTERM: after the rename
                if self.path.exists() and self.overwrite:
                    if self.path.is_dir():
                        shutil.rmtree(self.path)
                    else:
                        self.path.unlink()
                os.replace(tmpdir / self.path.name, self.path)
        except BaseException:
            if exc_type is None:
                raise
        finally:
            partial.remove()
        return False


# --- reading --------------------------------------------------------------------------------

@contextmanager
def open_reader(path):
    """Open a rosbag2 bag (MCAP or sqlite3) and yield the open ``AnyReader``.

    Messages are decoded with the definitions stored in the bag, or the Jazzy typestore when
    the bag has none. Use ``iter_messages`` to have decoding errors raised as ``BagError``.

    :param path: the bag folder (or its single storage file).
    :raises BagError: when the path is missing or is not a readable rosbag2 bag.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag (path does not exist)')
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
    try:
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as err:  # noqa: B902 - every reader failure becomes one message
        raise BagError(f'{path}: cannot open bag (corrupt or truncated?): '
                       f'{_one_line(err)}') from None
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:  # noqa: B902 - closing a broken reader must not mask the cause
            pass


def bag_info(path):
    """Return a summary of a bag: topics, counts, time range and metadata custom_data.

    :returns: ``{'topics': {topic: (msgtype, count)}, 'custom_data': {str: str},
        'start_ns': int, 'end_ns': int, 'message_count': int}``.
    :raises BagError: when the bag cannot be opened.
    """
    with open_reader(path) as reader:
        topics = {}
        for conn in reader.connections:
            typ, count = topics.get(conn.topic, (conn.msgtype, 0))
            topics[conn.topic] = (typ, count + conn.msgcount)
        custom = {}
        for r in reader.readers:
            meta = getattr(getattr(r, 'storage', r), 'metadata', None)
            custom.update(getattr(meta, 'custom', None) or {})
        return {'topics': topics, 'custom_data': custom, 'start_ns': reader.start_time,
                'end_ns': reader.end_time, 'message_count': reader.message_count}


WORLD_FRAME_KEYS = ('scenario.world_frame', 'world_frame')


def bag_world_frame(path):
    """Return the world frame a bag's metadata declares (``enu``, ``ned``, ``nwu``), or None.

    :param path: the bag folder; its ``custom_data`` key ``scenario.world_frame`` (written by
        ``estimator simulate``) or ``world_frame`` names the frame.
    :raises BagError: when the bag cannot be opened.
    """
    from estimator.settings import WORLD_FRAMES

    from estimator import mcapio  # it reads bags with this module
    fast = mcapio.open_bag(path)  # metadata.yaml through libyaml, when rosbags reads as it
    if fast is None:
        custom = bag_info(path).get('custom_data') or {}
    else:
        with fast:
            custom = fast.info().get('custom_data') or {}
    for key in WORLD_FRAME_KEYS:
        value = str(custom.get(key, '')).strip().strip('"').lower()
        if value in WORLD_FRAMES:
            return value
    return None


def iter_messages(path, topics=None):
    """Yield ``(topic, log_time_ns, msg)`` in log-time order.

    :param path: the bag folder.
    :param topics: iterable of topic names to read, or None for all; a named topic that is
        not in the bag raises.
    :raises BagError: on a missing, unreadable, truncated or corrupt bag, or a missing topic.
    """
    with open_reader(path) as reader:
        conns = reader.connections
        if topics is not None:
            wanted = list(topics)
            have = {c.topic for c in conns}
            missing = [t for t in wanted if t not in have]
            if missing:
                raise BagError(f'{path}: topic(s) {", ".join(missing)} not in the bag '
                               f'(it has {", ".join(sorted(have)) or "no topics"})')
            conns = [c for c in conns if c.topic in set(wanted)]
        try:
            for conn, t, raw in reader.messages(connections=conns):
                yield conn.topic, t, reader.deserialize(raw, conn.msgtype)
        except BagError:
            raise
        except Exception as err:  # noqa: B902 - truncated chunks, bad CRCs, bad CDR
            raise BagError(f'{path}: corrupt or truncated bag: {_one_line(err)}') from None


def _arrays(msgtype, msgs):
    n = len(msgs)
    stamps = np.fromiter((stamp_to_ns(m.header.stamp) for m in msgs), dtype=np.int64, count=n)
    out = {'stamps_ns': stamps}
    if msgtype == IMU:
        out['gyro'] = np.array([(m.angular_velocity.x, m.angular_velocity.y,
                                 m.angular_velocity.z) for m in msgs], dtype=float).reshape(n, 3)
        out['accel'] = np.array([(m.linear_acceleration.x, m.linear_acceleration.y,
                                  m.linear_acceleration.z) for m in msgs],
                                dtype=float).reshape(n, 3)
    elif msgtype == MAG:
        out['mag'] = np.array([(m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z)
                               for m in msgs], dtype=float).reshape(n, 3)
    elif msgtype == POSE:
        out['q'] = np.array([(m.pose.orientation.x, m.pose.orientation.y,
                              m.pose.orientation.z, m.pose.orientation.w) for m in msgs],
                            dtype=float).reshape(n, 4)
        out['position'] = np.array([(m.pose.position.x, m.pose.position.y, m.pose.position.z)
                                    for m in msgs], dtype=float).reshape(n, 3)
    return out


def read_topic_arrays(path, topics):
    """Read sensor topics of a bag into numpy arrays.

    Stamps are header stamps. Per message type the result holds:
    ``sensor_msgs/msg/Imu``: ``stamps_ns`` (N,) int64, ``gyro`` (N, 3) rad/s, ``accel``
    (N, 3) m/s^2; ``sensor_msgs/msg/MagneticField``: ``stamps_ns``, ``mag`` (N, 3) T;
    ``geometry_msgs/msg/PoseStamped``: ``stamps_ns``, ``q`` (N, 4) x, y, z, w, ``position``
    (N, 3) m. Every topic also has ``log_ns`` (N,) int64 and ``frame_id`` (of its first
    message, '' when empty).

    :param path: the bag folder.
    :param topics: topic names (of the three types above).
    :returns: ``{topic: {name: array}}``.
    :raises BagError: on a missing or corrupt bag, a missing topic, or another message type.
    """
    topics = list(topics)
    with open_reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    for t in topics:
        if t in types and types[t] not in (IMU, MAG, POSE):
            raise BagError(f'{path}: topic {t} has type {types[t]}, not Imu, MagneticField '
                           f'or PoseStamped')
    msgs = {t: [] for t in topics}
    logs = {t: [] for t in topics}
    for topic, log_ns, msg in iter_messages(path, topics):
        msgs[topic].append(msg)
        logs[topic].append(log_ns)
    out = {}
    for t in topics:
        out[t] = _arrays(types[t], msgs[t])
        out[t]['log_ns'] = np.asarray(logs[t], dtype=np.int64)
        out[t]['frame_id'] = msgs[t][0].header.frame_id if msgs[t] else ''
    return out


# --- fast CDR paths (the layouts: estimator/cdr.py) ----------------------------------------

_XYZW = {3: ('x', 'y', 'z'), 4: ('x', 'y', 'z', 'w')}


def _flat_values(msg, msgtype):
    """Return the float64 fields of a message object after its header, in CDR order."""
    out = []
    for path, count in FLAT_FIELDS[msgtype]:
        obj = msg
        for part in path.split('.'):
            obj = getattr(obj, part)
        if count == 9:
            out.extend(float(x) for x in np.asarray(obj, dtype=float).reshape(9))
        else:
            out.extend(float(getattr(obj, a)) for a in _XYZW[count])
    return out


def _decode_group(rows, k):
    """Decode ``rows`` (m, L) uint8, messages of one length L; return (ok, stamps, ids, vals).

    ``ok`` (m,) bool marks the rows that are well-formed little-endian CDR of the layout.
    """
    m, length = rows.shape
    d0 = length - 4 - 8 * k
    ok = np.zeros(m, dtype=bool)
    if d0 < 13 or d0 % 8:
        return ok, None, None, None
    ok = np.all(rows[:, :4] == np.frombuffer(CDR_LE, dtype=np.uint8), axis=1)
    slen = np.ascontiguousarray(rows[:, 12:16]).view('<u4').reshape(m).astype(np.int64)
    ok &= (slen >= 1) & ((12 + slen + 7) & ~7 == d0)
    nul = np.minimum(15 + slen, d0 + 3)
    ok &= rows[np.arange(m), nul] == 0
    sec = np.ascontiguousarray(rows[:, 4:8]).view('<i4').reshape(m).astype(np.int64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view('<u4').reshape(m).astype(np.int64)
    stamps = sec * 1_000_000_000 + nsec
    vals = np.ascontiguousarray(rows[:, 4 + d0:]).view('<f8').astype(float, copy=False)
    good = np.flatnonzero(ok)
    heads = rows[:, 12:4 + d0] if len(good) == m else rows[good, 12:4 + d0]
    if len(good) and np.all(heads == heads[0]):
        # One frame_id for the whole group: decode it once.
        try:
            return ok, stamps, [rows[good[0], 16:15 + slen[good[0]]].tobytes().decode()] * m, \
                vals
        except UnicodeDecodeError:
            return np.zeros(m, dtype=bool), stamps, [None] * m, vals
    ids = [None] * m
    cache = {}
    for i in good:
        key = rows[i, 16:15 + slen[i]].tobytes()
        name = cache.get(key)
        if name is None:
            try:
                name = cache[key] = key.decode()
            except UnicodeDecodeError:
                ok[i] = False
                continue
        ids[i] = name
    return ok, stamps, ids, vals


def decode_stamped(raws, msgtype, deserialize=None, fast=True):
    """Decode the CDR bytes of Imu, MagneticField or PoseStamped messages in bulk.

    Little-endian messages of the standard layout are read with numpy; every other one
    (big-endian, or anything that does not add up) is decoded with rosbags, so the result
    equals rosbags' own decoding on every message.

    :param raws: sequence of n CDR byte strings, all of type ``msgtype``, or an (n, L)
        uint8 array of n messages of L bytes each.
    :param msgtype: ``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/MagneticField`` or
        ``geometry_msgs/msg/PoseStamped``.
    :param deserialize: ``f(raw, msgtype) -> message`` for the fallback (default: the Jazzy
        typestore, raising ``BagError`` on bytes that do not decode).
    :param fast: False decodes every message with ``deserialize`` (the reference path).
    :returns: ``(stamps_ns (n,) int64 header stamps, frame_ids list of n str, values (n, K)
        float64 of the fields after the header in CDR order (see ``FLAT_FIELDS``),
        n_fallback int)``.
    """
    k = _n_values(msgtype)
    deserialize = deserialize or globals()['deserialize']
    n = len(raws)
    stamps = np.zeros(n, dtype=np.int64)
    vals = np.zeros((n, k))
    ids = [''] * n
    if n == 0:
        return stamps, ids, vals, 0
    table = isinstance(raws, np.ndarray)
    if table:
        if raws.ndim != 2 or raws.dtype != np.uint8:
            raise ValueError(f'raws must be a list of bytes or an (n, L) uint8 array, got '
                             f'{raws.dtype} {raws.shape}')
        lens = np.full(n, raws.shape[1], dtype=np.int64)
    else:
        lens = np.fromiter(map(len, raws), dtype=np.int64, count=n)
    ok_all = np.zeros(n, dtype=bool)
    first = int(lens[0])
    groups = [(None, first)] if np.all(lens == first) else \
        [(np.flatnonzero(lens == length), int(length)) for length in np.unique(lens)]
    if not fast:
        groups = []
    for idx, length in groups:
        if table:
            rows = raws
        else:
            part = raws if idx is None else [raws[i] for i in idx]
            rows = np.frombuffer(b''.join(part), dtype=np.uint8).reshape(len(part), length)
        if length < 4 + 8 * k + 13:
            continue
        ok, st, gid, gv = _decode_group(rows, k)
        if idx is None and ok.all():
            stamps, ids, vals = st, gid, gv
            ok_all[:] = True
            break
        if not ok.any():
            continue
        where = np.arange(n) if idx is None else idx
        stamps[where[ok]] = st[ok]
        vals[where[ok]] = gv[ok]
        for i, j in zip(np.flatnonzero(ok), where[ok]):
            ids[j] = gid[i]
        ok_all[where[ok]] = True
    bad = np.flatnonzero(~ok_all)
    for i in bad:
        msg = deserialize(raws[i].tobytes() if table else raws[i], msgtype)
        stamps[i] = stamp_to_ns(msg.header.stamp)
        ids[i] = msg.header.frame_id
        vals[i] = _flat_values(msg, msgtype)
    return stamps, ids, vals, int(len(bad))


def split_values(values, msgtype):
    """Return ``{field path: (n, count) view}`` of ``decode_stamped``'s values."""
    out, c = {}, 0
    for path, count in FLAT_FIELDS[msgtype]:
        out[path] = values[:, c:c + count]
        c += count
    return out


def same_definition(typestore, msgtype):
    """Return True when ``typestore`` defines ``msgtype`` as the Jazzy typestore does.

    A bag that stores another definition under the same name is decoded by rosbags only.
    """
    try:
        return typestore.generate_msgdef(msgtype)[1] == TYPESTORE.generate_msgdef(msgtype)[1]
    except Exception:  # noqa: B902 - an unknown or broken definition: no fast path
        return False


def iter_raw_chunks(path, topics, chunk_size=1024):
    """Yield the raw messages of a bag in log-time order, ``chunk_size`` at a time.

    :param path: the bag folder.
    :param topics: topic names to read (each must be in the bag).
    :param chunk_size: messages per chunk.
    :returns: generator of ``(reader, [(connection, log_ns, raw bytes)])``; the reader is the
        open ``AnyReader`` (for its ``typestore`` and ``deserialize``).
    :raises BagError: on a missing, unreadable, truncated or corrupt bag, or a missing topic.
    """
    if int(chunk_size) < 1:
        raise ValueError(f'chunk_size must be >= 1, got {chunk_size}')
    with open_reader(path) as reader:
        have = {c.topic for c in reader.connections}
        missing = [t for t in topics if t not in have]
        if missing:
            raise BagError(f'{path}: topic(s) {", ".join(missing)} not in the bag '
                           f'(it has {", ".join(sorted(have)) or "no topics"})')
        conns = [c for c in reader.connections if c.topic in set(topics)]
        chunk = []
        try:
            for item in reader.messages(connections=conns):
                chunk.append(item)
                if len(chunk) >= chunk_size:
                    yield reader, chunk
                    chunk = []
        except BagError:
            raise
        except Exception as err:  # noqa: B902 - truncated chunks, bad CRCs
            raise BagError(f'{path}: corrupt or truncated bag: {_one_line(err)}') from None
        if chunk:
            yield reader, chunk


# --- a bag as the filter's input arrays ---------------------------------------------------


@dataclass
class BagArrays:
    """A bag's inputs in the replay's order, and its ground truth.

    :param kinds: (N,) int8, 0 = IMU, 1 = magnetometer (``estimator.filter.layout.IMU`` /
        ``MAG``), in header-stamp order (ties: bag order).
    :param stamps_ns: (N,) int64 header stamps.
    :param values: (N, 6) float64: gyro rad/s and specific force m/s^2, body (IMU) or the
        field in T, body (magnetometer, the first three columns; the others zero).
    :param gt_stamps_ns: (G,) int64 or None; ``gt_q``: (G, 4) x, y, z, w or None.
    :param name: a label (the bag's folder name).
    """

    kinds: np.ndarray
    stamps_ns: np.ndarray
    values: np.ndarray
    gt_stamps_ns: np.ndarray = None
    gt_q: np.ndarray = None
    name: str = ''


def load_arrays(path):
    """Read a bag's IMU, magnetometer and ground-truth messages (``replay.load_inputs``' order).

    The values only: the messages' covariance fields are not read.

    :param path: the bag folder.
    :returns: ``BagArrays``.
    :raises BagError: when the bag cannot be read or has no IMU topic.
    """
    from estimator import replay  # replay reads bags with this module
    path = Path(path)
    inputs = replay.load_inputs(path)
    n = len(inputs.events)
    kinds = np.empty(n, dtype=np.int8)
    stamps = np.empty(n, dtype=np.int64)
    values = np.zeros((n, 6))
    for i, (t, kind, msg) in enumerate(inputs.events):
        kinds[i] = kind
        stamps[i] = t
        if kind == replay._IMU:
            g, a = msg.angular_velocity, msg.linear_acceleration
            values[i] = (g.x, g.y, g.z, a.x, a.y, a.z)
        else:
            f = msg.magnetic_field
            values[i, 0:3] = (f.x, f.y, f.z)
    return BagArrays(kinds, stamps, values, inputs.gt_stamps_ns, inputs.gt_q, path.name)
