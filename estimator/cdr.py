"""CDR layouts of Imu, MagneticField and PoseStamped, read and written without rosbags.

Imu, MagneticField and PoseStamped are a std_msgs/Header (int32 sec, uint32 nanosec, string
frame_id) followed only by float64s. In little-endian CDR (encapsulation header 00 01 00 00)
the doubles start at the first multiple of 8 (counted from the end of the 4-byte encapsulation
header) after the frame_id's NUL, so once the frame_id's length is known the whole message is a
fixed layout. ``encode_stamped`` writes it in bulk (numpy), ``decode_one`` reads one message
(struct); ``bag.decode_stamped`` reads many with numpy and decodes everything else (big-endian,
a length that does not add up, a missing NUL, bad UTF-8) with rosbags. numpy and the standard
library only: the live node imports this, not rosbags.
"""

import struct

import numpy as np

IMU = 'sensor_msgs/msg/Imu'
MAG = 'sensor_msgs/msg/MagneticField'
POSE = 'geometry_msgs/msg/PoseStamped'

CDR_LE = b'\x00\x01\x00\x00'

# Float64 fields after the header: (field path, count), in CDR order.
FLAT_FIELDS = {
    IMU: (('orientation', 4), ('orientation_covariance', 9), ('angular_velocity', 3),
          ('angular_velocity_covariance', 9), ('linear_acceleration', 3),
          ('linear_acceleration_covariance', 9)),
    MAG: (('magnetic_field', 3), ('magnetic_field_covariance', 9)),
    POSE: (('pose.position', 3), ('pose.orientation', 4)),
}


def _n_values(msgtype):
    try:
        return sum(c for _, c in FLAT_FIELDS[msgtype])
    except KeyError:
        raise ValueError(f'no fast CDR path for {msgtype!r}; one of '
                         f'{", ".join(FLAT_FIELDS)}') from None


def _header_block(frame_id):
    """Return ``(bytes of strlen + frame_id + NUL + padding, d0)``; d0 = offset of the doubles.

    d0 is counted from the end of the 4-byte encapsulation header.
    """
    s = frame_id.encode() + b'\x00'
    d0 = (12 + len(s) + 7) & ~7
    return len(s).to_bytes(4, 'little') + s + b'\x00' * (d0 - 12 - len(s)), d0


_STAMP_LEN = struct.Struct('<iII')  # header sec, nanosec and the frame_id's length
_DOUBLES = {}
_FRAME_IDS = {}  # the frame_id bytes (NUL included) of messages seen -> str


def decode_one(raw, msgtype):
    """Decode one Imu, MagneticField or PoseStamped message of the standard layout.

    The scalar twin of ``bag.decode_stamped`` for one message at a time (the live node): it
    accepts exactly the messages ``bag.decode_stamped`` reads without its fallback
    (little-endian CDR, a length that adds up, a NUL-terminated UTF-8 frame_id) and returns
    None for every other one, which the caller then decodes another way. Per message it costs
    a few struct calls instead of the numpy set-up of a bulk call.

    :param raw: the CDR bytes of one message of type ``msgtype``.
    :param msgtype: ``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/MagneticField`` or
        ``geometry_msgs/msg/PoseStamped``.
    :returns: ``(sec int, nanosec int, frame_id str, values tuple of K floats)`` with the
        fields after the header in CDR order (see ``FLAT_FIELDS``), or None.
    """
    unpack = _DOUBLES.get(msgtype)
    if unpack is None:
        unpack = _DOUBLES[msgtype] = struct.Struct(f'<{_n_values(msgtype)}d').unpack_from
    n = len(raw)
    d0 = n - 4 - 8 * _n_values(msgtype)
    if d0 < 16 or d0 % 8 or raw[:4] != CDR_LE:
        return None
    sec, nanosec, slen = _STAMP_LEN.unpack_from(raw, 4)
    if slen < 1 or (12 + slen + 7) & ~7 != d0 or raw[15 + slen] != 0:
        return None
    key = raw[16:16 + slen]
    frame_id = _FRAME_IDS.get(key)
    if frame_id is None:
        try:
            frame_id = key[:-1].decode()
        except UnicodeDecodeError:
            return None
        if len(_FRAME_IDS) > 255:
            _FRAME_IDS.clear()
        _FRAME_IDS[key] = frame_id
    return sec, nanosec, frame_id, unpack(raw, 4 + d0)


def encode_stamped(stamps_ns, frame_id, values, msgtype, as_rows=False):
    """Serialise Imu, MagneticField or PoseStamped messages in bulk; return a list of bytes.

    The bytes equal rosbags' ``serialize_cdr`` of the same message (little-endian CDR).

    :param stamps_ns: (n,) header stamps in ns, int.
    :param frame_id: one frame_id for all n messages, str.
    :param values: (n, K) float64 fields after the header in CDR order (see ``FLAT_FIELDS``).
    :param msgtype: one of the three types.
    :param as_rows: return the (n, L) uint8 array of the n messages (L bytes each) instead.
    """
    k = _n_values(msgtype)
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype='<f8')
    n = len(stamps)
    if values.shape != (n, k):
        raise ValueError(f'values must have shape ({n}, {k}) for {msgtype}, '
                         f'got {values.shape}')
    block, d0 = _header_block(str(frame_id))
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    if n and (sec.min() < -2**31 or sec.max() >= 2**31):
        raise ValueError('stamps do not fit a builtin_interfaces/Time (int32 seconds)')
    length = 4 + d0 + 8 * k
    out = np.empty((n, length), dtype=np.uint8)
    out[:, :4] = np.frombuffer(CDR_LE, dtype=np.uint8)
    out[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
    out[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
    out[:, 12:4 + d0] = np.frombuffer(block, dtype=np.uint8)
    out[:, 4 + d0:] = np.ascontiguousarray(values).view(np.uint8).reshape(n, 8 * k)
    if as_rows:
        return out
    blob = out.tobytes()
    return [blob[i:i + length] for i in range(0, n * length, length)]


def _cdr_strings(parts, pos, texts):
    """Append CDR strings (4-aligned length with the NUL, bytes, NUL) to ``parts``.

    :param pos: the length written so far (from the end of the encapsulation header).
    :param texts: a list or tuple of str.
    :returns: the new length.
    """
    if not texts:
        return pos
    get = _STRINGS.get
    recs = [get(text) or _string_record(text) for text in texts]
    pad = -pos % 4
    if pad:  # the first string's alignment; each record keeps the next one aligned
        parts.append(_PADS[pad])
    last = recs[-1]
    n_last = 4 + _U32.unpack_from(last)[0]  # the last record without its padding
    parts.extend(recs[:-1])
    parts.append(last[:n_last])
    return pos + pad + sum(map(len, recs)) - len(last) + n_last


def _string_record(text):
    """Return the CDR record of ``text`` padded to a multiple of 4 bytes (and cache it)."""
    data = text.encode()
    rec = _U32.pack(len(data) + 1) + data + b'\x00'
    rec += _PADS[-len(rec) % 4]
    if len(_STRINGS) >= _STRINGS_MAX:
        _STRINGS.clear()
    _STRINGS[text] = rec
    return rec


_U32 = struct.Struct('<I')
_PADS = (b'', b'\x00', b'\x00\x00', b'\x00\x00\x00')
# The CDR records (length, bytes, NUL, padding to 4) of strings written lately: a diagnostics
# report's keys and most of its values repeat from one report to the next.
_STRINGS = {}
_STRINGS_MAX = 1024


def encode_diagnostic_array(stamp_ns, frame_id, statuses):
    """Serialise a ``diagnostic_msgs/DiagnosticArray``; return its CDR bytes.

    The bytes equal rosbags' ``serialize_cdr`` of the same message (little-endian CDR).

    :param stamp_ns: header stamp in ns, int.
    :param frame_id: header frame_id, str.
    :param statuses: ``[(level int 0..255, name str, message str, hardware_id str,
        [(key str, value str)])]``.
    """
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise ValueError('the stamp does not fit a builtin_interfaces/Time (int32 seconds)')
    parts = [CDR_LE, struct.pack('<iI', sec, nsec)]  # lengths count after the 4-byte header
    pos = _cdr_strings(parts, 8, (frame_id,))
    for count, texts in [(len(statuses), ())] + [
            x for level, name, message, hardware_id, values in statuses
            for x in ((None, (int(level), name, message, hardware_id)),
                      (len(values), [t for kv in values for t in kv]))]:
        if count is None:  # a status: its level byte, then three strings
            parts.append(struct.pack('<B', texts[0]))
            pos = _cdr_strings(parts, pos + 1, texts[1:])
            continue
        pad = -pos % 4
        parts.append(b'\x00' * pad + _U32.pack(count))
        pos = _cdr_strings(parts, pos + pad + 4, texts)
    return b''.join(parts)
