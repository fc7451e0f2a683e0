"""``/tf`` in bags: tf2_msgs/TFMessage of the world -> body transform, in bulk (rosbags' CDR).

tf2's conventions: one ``geometry_msgs/TransformStamped`` per message, ``header.frame_id`` the
parent (the world frame), ``child_frame_id`` the body frame, ``header.stamp`` the IMU stamp,
the rotation the child's orientation in the parent (the published orientation), translation
zero (this package estimates attitude only).
"""

import numpy as np

from estimator import bag as bagio

TF_TOPIC = '/tf'
TF_MESSAGE = 'tf2_msgs/msg/TFMessage'


def tf_message(stamp_ns, parent, child, q_xyzw):
    """Return one ``tf2_msgs/TFMessage`` (rosbags object) of the transform parent -> child.

    :param stamp_ns: header stamp, int ns.
    :param parent: header.frame_id (the world frame).
    :param child: child_frame_id (the body frame).
    :param q_xyzw: the child's orientation in the parent, x y z w.
    """
    t = bagio.TYPESTORE.types
    x, y, z, w = (float(v) for v in q_xyzw)
    transform = t['geometry_msgs/msg/Transform'](
        translation=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
        rotation=t['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w))
    stamped = t['geometry_msgs/msg/TransformStamped'](
        header=bagio.header(int(stamp_ns), parent), child_frame_id=child, transform=transform)
    return t[TF_MESSAGE](transforms=[stamped])


def encode_tf(stamps_ns, parent, child, q_xyzw, as_rows=False):
    """Serialise TFMessages of parent -> child in bulk; return a list of bytes.

    The bytes equal rosbags' serialisation of ``tf_message`` for each row (tested).

    :param stamps_ns: (n,) header stamps, int ns.
    :param parent: the world frame id.
    :param child: the body frame id.
    :param q_xyzw: (n, 4) orientations of the child in the parent.
    :param as_rows: return the (n, L) uint8 array of the n messages (L bytes each) instead.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    q = np.asarray(q_xyzw, dtype='<f8').reshape(-1, 4)
    n = len(stamps)
    if q.shape[0] != n:
        raise ValueError(f'need one quaternion per stamp, got {q.shape[0]} for {n}')
    template = np.frombuffer(bagio.serialize(tf_message(0, parent, child, (0, 0, 0, 1)),
                                             TF_MESSAGE), dtype=np.uint8)
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    if n and (sec.min() < -2**31 or sec.max() >= 2**31):
        raise ValueError('stamps do not fit a builtin_interfaces/Time (int32 seconds)')
    out = np.repeat(template[None, :], n, axis=0)
    # encapsulation (4) + sequence length (4), then the header stamp; the rotation ends it.
    out[:, 8:12] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
    out[:, 12:16] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
    out[:, -32:] = np.ascontiguousarray(q).view(np.uint8).reshape(n, 32)
    if as_rows:
        return out
    blob = out.tobytes()
    length = len(template)
    return [blob[i:i + length] for i in range(0, n * length, length)]
