"""Quaternion algebra of the seed note, numpy only.

Storage order is the note's ``q = [e1, e2, e3, eta]`` (vector first, scalar last), which is
also the field order of ``geometry_msgs/Quaternion`` (x, y, z, w): no reordering at the ROS
edge. ``eta = cos(phi / 2)`` and ``e = a sin(phi / 2)`` for a rotation by ``phi`` about the
unit axis ``a`` (eq. 6.14).

Frames: ``C(q)`` (eq. 6.15) maps coordinates in the world (navigation) frame to the body
frame, ``r_body = C(q) @ r_world``. Read as a ROS orientation, the same ``q`` is the body
frame's orientation in the world frame (``C(q).T`` rotates body vectors into the world).

Composition: if ``q21`` takes frame 1 to frame 2 and ``q32`` takes 2 to 3, then
``q31 = multiply(q21, q32)`` (Hamilton's product in this storage order) and
``C(q31) = C(q32) @ C(q21)``. In operator form ``q31 = plus(q32) @ q21 = oplus(q21) @ q32``.

Functions take arrays whose last axis holds the vector (3) or quaternion (4) and broadcast
over leading axes where that is cheap. Public functions validate their arguments and raise
``ValueError``; the filter's hot path uses its own inlined arithmetic.
"""

import numpy as np

# A quaternion whose norm differs from 1 by more than this is not accepted as a rotation.
UNIT_TOLERANCE = 1e-6

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _as_array(x, last, name):
    """Return ``x`` as a float array whose last axis has length ``last``, or raise."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f'{name} must have a last axis of length {last}, got shape {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{name} must be finite, got {a!r}')
    return a


def _as_dt(dt):
    """Return the time step ``dt`` as a finite float, or raise ValueError."""
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f'dt must be a scalar time step in s, got {dt!r}') from None
    if not np.isfinite(value):
        raise ValueError(f'dt must be finite, got {dt!r}')
    return value


def _as_unit_quaternion(q, name='q'):
    """Return ``q`` as an array of unit quaternions (shape (..., 4)), or raise ValueError."""
    a = _as_array(q, 4, name)
    norm = np.linalg.norm(a, axis=-1)
    if np.any(np.abs(norm - 1.0) > UNIT_TOLERANCE):
        raise ValueError(
            f'{name} must be a unit quaternion [e1, e2, e3, eta] (|norm - 1| <= '
            f'{UNIT_TOLERANCE:g}), got norm {norm}; call normalize() first')
    return a


def skew(p):
    """Return the skew matrix ``[p x]`` of eq. 6.2, so that ``[p x] @ r == cross(p, r)``.

    :param p: vector(s), shape (..., 3), any unit and frame.
    :returns: shape (..., 3, 3).
    """
    p = _as_array(p, 3, 'p')
    out = np.zeros(p.shape[:-1] + (3, 3))
    out[..., 0, 1] = -p[..., 2]
    out[..., 0, 2] = p[..., 1]
    out[..., 1, 0] = p[..., 2]
    out[..., 1, 2] = -p[..., 0]
    out[..., 2, 0] = -p[..., 1]
    out[..., 2, 1] = p[..., 0]
    return out


def normalize(q):
    """Return ``q`` scaled to unit norm.

    :param q: quaternion(s) ``[e1, e2, e3, eta]``, shape (..., 4), finite and non-zero.
    :returns: unit quaternion(s), shape (..., 4), same sign as the input.
    :raises ValueError: on non-finite input or a norm below 1e-12.
    """
    q = _as_array(q, 4, 'q')
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError('cannot normalise a quaternion of (near) zero norm')
    return q / norm


def rotation_matrix(q):
    """Return ``C(q)`` of eq. 6.15, the matrix that maps world coordinates to body coordinates.

    ``C = (eta^2 - e.e) I + 2 e e^T - 2 eta [e x]``; ``r_body = C @ r_world``.

    :param q: unit quaternion(s) ``[e1, e2, e3, eta]``, shape (..., 4).
    :returns: rotation matrix (matrices), shape (..., 3, 3).
    """
    q = _as_unit_quaternion(q)
    e = q[..., :3]
    eta = q[..., 3]
    ee = np.einsum('...i,...j->...ij', e, e)
    c = ((eta ** 2 - np.sum(e * e, axis=-1))[..., None, None] * np.eye(3)
         + 2.0 * ee - 2.0 * eta[..., None, None] * skew(e))
    return c


def matrix_from_axis_angle(axis, angle):
    """Return ``C`` of eq. 6.12: ``cos(phi) I + (1 - cos(phi)) a a^T - sin(phi) [a x]``.

    This is the matrix ``C_21`` taking frame-1 coordinates to frame-2 coordinates when frame 2
    is frame 1 rotated by ``angle`` about ``axis``; it equals ``rotation_matrix`` of
    ``from_axis_angle(axis, angle)``.

    :param axis: rotation axis, shape (..., 3), non-zero (normalised here).
    :param angle: rotation angle in rad, shape (...).
    :returns: shape (..., 3, 3).
    """
    a = _unit_axis(axis)
    phi = np.asarray(angle, dtype=float)[..., None, None]
    if not np.all(np.isfinite(phi)):
        raise ValueError('angle must be finite')
    aa = np.einsum('...i,...j->...ij', a, a)
    return np.cos(phi) * np.eye(3) + (1.0 - np.cos(phi)) * aa - np.sin(phi) * skew(a)


def _unit_axis(axis):
    a = _as_array(axis, 3, 'axis')
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError('axis must be non-zero')
    return a / n


def from_axis_angle(axis, angle):
    """Return ``q = [a sin(phi / 2), cos(phi / 2)]`` (eq. 6.14).

    :param axis: rotation axis, shape (..., 3), non-zero (normalised here).
    :param angle: rotation angle ``phi`` in rad, shape (...).
    :returns: unit quaternion(s), shape (..., 4).
    """
    a = _unit_axis(axis)
    half = 0.5 * np.asarray(angle, dtype=float)
    if not np.all(np.isfinite(half)):
        raise ValueError('angle must be finite')
    shape = np.broadcast_shapes(a.shape[:-1], half.shape)
    a = np.broadcast_to(a, shape + (3,))
    half = np.broadcast_to(half, shape)
    return np.concatenate([a * np.sin(half)[..., None], np.cos(half)[..., None]], axis=-1)


def from_matrix(c):
    """Return the unit quaternion ``q`` with ``rotation_matrix(q) == c`` (up to sign).

    Shepperd's method: of the four solutions of the seed note (pivots ``eta``, ``e1``, ``e2``,
    ``e3``), the one whose pivot is largest is used, i.e. the most positive of
    ``(T, c11, c22, c33)`` with ``T = trace(c)``. Exact on 180-degree rotations; a matrix that
    is orthonormal only to round-off gives a unit quaternion (the result is normalised).

    :param c: rotation matrix (matrices) in the ``C(q)`` sense (world to body), shape (..., 3, 3).
    :returns: unit quaternion(s) ``[e1, e2, e3, eta]``, shape (..., 4); ``eta >= 0`` when the
        ``eta`` pivot is used.
    :raises ValueError: if ``c`` is not finite or not a rotation to within 1e-6.
    """
    c = np.asarray(c, dtype=float)
    if c.ndim < 2 or c.shape[-2:] != (3, 3):
        raise ValueError(f'c must have shape (..., 3, 3), got {c.shape}')
    if not np.all(np.isfinite(c)):
        raise ValueError('c must be finite')
    err = np.abs(np.einsum('...ki,...kj->...ij', c, c) - np.eye(3)).max(axis=(-2, -1))
    if np.any(err > UNIT_TOLERANCE) or np.any(np.linalg.det(c) <= 0.0):
        raise ValueError('c must be a rotation matrix (orthonormal, det +1)')
    c11, c12, c13 = c[..., 0, 0], c[..., 0, 1], c[..., 0, 2]
    c21, c22, c23 = c[..., 1, 0], c[..., 1, 1], c[..., 1, 2]
    c31, c32, c33 = c[..., 2, 0], c[..., 2, 1], c[..., 2, 2]
    t = c11 + c22 + c33
    pivots = np.stack([t, c11, c22, c33], axis=-1)
    which = np.argmax(pivots, axis=-1)
    q = np.empty(c.shape[:-2] + (4,))
    # eta pivot: eta = sqrt(1 + T) / 2.
    s = np.sqrt(np.maximum(1.0 + t, 0.0)) * 2.0  # 4 eta
    s = np.where(s > 0.0, s, 1.0)
    q_eta = np.stack([(c23 - c32) / s, (c31 - c13) / s, (c12 - c21) / s, 0.25 * s], axis=-1)
    # e1 pivot: e1 = sqrt(1 + 2 c11 - T) / 2.
    s = np.sqrt(np.maximum(1.0 + 2.0 * c11 - t, 0.0)) * 2.0  # 4 e1
    s = np.where(s > 0.0, s, 1.0)
    q_e1 = np.stack([0.25 * s, (c12 + c21) / s, (c13 + c31) / s, (c23 - c32) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + 2.0 * c22 - t, 0.0)) * 2.0  # 4 e2
    s = np.where(s > 0.0, s, 1.0)
    q_e2 = np.stack([(c12 + c21) / s, 0.25 * s, (c23 + c32) / s, (c31 - c13) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + 2.0 * c33 - t, 0.0)) * 2.0  # 4 e3
    s = np.where(s > 0.0, s, 1.0)
    q_e3 = np.stack([(c13 + c31) / s, (c23 + c32) / s, 0.25 * s, (c12 - c21) / s], axis=-1)
    cands = np.stack([q_eta, q_e1, q_e2, q_e3], axis=-2)
    q = np.take_along_axis(cands, which[..., None, None], axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def plus(q):
    """Return ``q^+`` of eq. 6.17: ``[[eta I - [e x], e], [-e^T, eta]]``.

    ``plus(q) @ p == multiply(p, q)`` (multiplication by ``q`` on the right).

    :param q: quaternion(s), shape (..., 4).
    :returns: shape (..., 4, 4).
    """
    return _operator(q, -1.0)


def oplus(q):
    """Return ``q^(+)`` (circle-plus) of eq. 6.17: ``[[eta I + [e x], e], [-e^T, eta]]``.

    ``oplus(q) @ p == multiply(q, p)`` (multiplication by ``q`` on the left).

    :param q: quaternion(s), shape (..., 4).
    :returns: shape (..., 4, 4).
    """
    return _operator(q, 1.0)


def _operator(q, sign):
    q = _as_array(q, 4, 'q')
    e = q[..., :3]
    eta = q[..., 3]
    out = np.zeros(q.shape[:-1] + (4, 4))
    out[..., :3, :3] = eta[..., None, None] * np.eye(3) + sign * skew(e)
    out[..., :3, 3] = e
    out[..., 3, :3] = -e
    out[..., 3, 3] = eta
    return out


def inverse(q):
    """Return ``q^-1 = [-e, eta]`` (eq. 6.18), the inverse of a unit quaternion.

    :param q: unit quaternion(s), shape (..., 4).
    :returns: shape (..., 4).
    """
    q = _as_unit_quaternion(q)
    out = q.copy()
    out[..., :3] = -out[..., :3]
    return out


def multiply(q21, q32):
    """Return ``q31 = q21 (x) q32``, the note's element formulas (Hamilton's product).

    ``eta31 = eta21 eta32 - e21.e32``; ``e31 = eta21 e32 + eta32 e21 + e21 x e32``. If ``q21``
    takes frame 1 to 2 and ``q32`` takes 2 to 3, ``q31`` takes 1 to 3 and
    ``C(q31) = C(q32) C(q21)``.

    :param q21: quaternion(s), shape (..., 4).
    :param q32: quaternion(s), shape (..., 4), broadcastable with ``q21``.
    :returns: shape (..., 4).
    """
    a = _as_array(q21, 4, 'q21')
    b = _as_array(q32, 4, 'q32')
    ea, na = a[..., :3], a[..., 3:]
    eb, nb = b[..., :3], b[..., 3:]
    e = na * eb + nb * ea + np.cross(ea, eb)
    n = na * nb - np.sum(ea * eb, axis=-1, keepdims=True)
    return np.concatenate([e, n], axis=-1)


def omega(w):
    """Return ``Omega(w) = [[-[w x], w], [-w^T, 0]]``, with ``dq/dt = 1/2 Omega(w) q``.

    :param w: body angular rate(s) in rad/s, body frame, shape (..., 3).
    :returns: shape (..., 4, 4).
    """
    w = _as_array(w, 3, 'w')
    out = np.zeros(w.shape[:-1] + (4, 4))
    out[..., :3, :3] = -skew(w)
    out[..., :3, 3] = w
    out[..., 3, :3] = -w
    return out


def small_angle_increment(w, dt):
    """Return ``a_k = [dt/2 w, 1]`` (not unit), with ``q_{k+1} ~ q_k (x) a_k``.

    :param w: body angular rate(s) in rad/s, body frame, shape (..., 3).
    :param dt: time step in s.
    :returns: shape (..., 4); normalise the product.
    """
    w = _as_array(w, 3, 'w')
    half = 0.5 * _as_dt(dt) * w
    return np.concatenate([half, np.ones(w.shape[:-1] + (1,))], axis=-1)


def exp_increment(w, dt):
    """Return the exact rotation increment ``[sin(|w| dt / 2) w / |w|, cos(|w| dt / 2)]``.

    For a rate ``w`` constant over the step, ``q_{k+1} = q_k (x) exp_increment(w, dt)``
    exactly (the exponential map of ``dt/2 [w, 0]``).

    :param w: body angular rate(s) in rad/s, body frame, shape (..., 3).
    :param dt: time step in s.
    :returns: unit quaternion(s), shape (..., 4).
    """
    w = _as_array(w, 3, 'w')
    dt = _as_dt(dt)
    rate = np.linalg.norm(w, axis=-1, keepdims=True)
    half = 0.5 * rate * dt
    # sin(half) / rate, with its Taylor series near zero rate.
    small = half < 1e-4
    safe_rate = np.where(small, 1.0, rate)
    sinc = np.where(small, 0.5 * dt * (1.0 - half ** 2 / 6.0), np.sin(half) / safe_rate)
    return np.concatenate([w * sinc, np.cos(half)], axis=-1)


def suh_third_order_step(q, w, w_prev, dt):
    """Propagate ``q`` over one step with Suh's third-order integrator, then normalise.

    ``q_{k+1} = [I + 3/4 Om_k T - 1/4 Om_{k-1} T - 1/6 |w_k|^2 T^2 I - 1/24 Om_{k-1} Om_k T^2
    - 1/48 |w_k|^2 Om_k T^3] q_k`` with ``Om = omega(w)``, which assumes the rate keeps
    changing linearly, as it did from ``w_prev`` to ``w`` (Suh 2010, eq. 15).

    The product is ``Om_{k-1} Om_k``, in this order: for ``dq/dt = 1/2 Omega(w(t)) q`` with a
    linear ``w(t)``, the Magnus expansion's commutator term ``T^2/48 [Om_k, Om_{k-1}]`` needs
    it. With ``Om_k Om_{k-1}`` the local error would be O(T^3) instead of O(T^4) (see
    ``test_suh_third_order_linear_rate``). For a constant rate both agree with
    ``exp_increment`` to O(T^5).

    :param q: unit quaternion ``[e1, e2, e3, eta]``, shape (4,).
    :param w: body rate at this step in rad/s, body frame, shape (3,).
    :param w_prev: body rate at the previous step in rad/s, shape (3,).
    :param dt: time step ``T`` in s.
    :returns: unit quaternion, shape (4,).
    """
    q = _as_unit_quaternion(q)
    if q.shape != (4,):
        raise ValueError(f'q must have shape (4,), got {q.shape}')
    om = omega(w)
    om_prev = omega(w_prev)
    if om.shape != (4, 4) or om_prev.shape != (4, 4):
        raise ValueError('w and w_prev must have shape (3,)')
    w2 = float(om[:3, 3] @ om[:3, 3])  # |w_k|^2
    t = _as_dt(dt)
    m = (np.eye(4) * (1.0 - w2 * t * t / 6.0) + 0.75 * t * om - 0.25 * t * om_prev
         - (t * t / 24.0) * om_prev @ om - (w2 * t ** 3 / 48.0) * om)
    return normalize(m @ q)


def angle_between(q1, q2):
    """Return the sign-invariant rotation angle between two attitudes, in rad.

    The angle of ``q1^-1 (x) q2``, ``2 atan2(|e|, |eta|)``, which equals
    ``2 acos(min(1, |<q1, q2>|))`` but stays accurate for small angles. ``q`` and ``-q``
    are the same attitude, so the result is in ``[0, pi]``.

    :param q1: unit quaternion(s), shape (..., 4).
    :param q2: unit quaternion(s), shape (..., 4), broadcastable with ``q1``.
    :returns: angle(s) in rad, shape (...).
    """
    d = multiply(inverse(q1), _as_unit_quaternion(q2, 'q2'))
    return 2.0 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3]))


def to_euler(q):
    """Return roll, pitch, yaw (rad) of the body's orientation in the world, for display.

    Fixed-axis x-y-z (REP 103): ``C(q)^T = Rz(yaw) Ry(pitch) Rx(roll)`` rotates body vectors
    into the world frame.

    :param q: unit quaternion(s), shape (..., 4).
    :returns: shape (..., 3): roll in [-pi, pi], pitch in [-pi/2, pi/2], yaw in [-pi, pi].
    """
    r = np.swapaxes(rotation_matrix(q), -1, -2)  # body to world
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler(roll, pitch, yaw):
    """Return the quaternion of a body orientation given as fixed-axis roll, pitch, yaw (rad).

    The inverse of ``to_euler``: ``C(q)^T = Rz(yaw) Ry(pitch) Rx(roll)``.

    :param roll: rotation about world x in rad, shape (...).
    :param pitch: rotation about world y in rad, shape (...).
    :param yaw: rotation about world z in rad, shape (...).
    :returns: unit quaternion(s), shape (..., 4).
    """
    hr, hp, hy = (0.5 * np.asarray(v, dtype=float) for v in (roll, pitch, yaw))
    if not (np.all(np.isfinite(hr)) and np.all(np.isfinite(hp)) and np.all(np.isfinite(hy))):
        raise ValueError('roll, pitch and yaw must be finite')
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    q = np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)
    return q


def rotate_to_body(q, r_world):
    """Return ``C(q) @ r_world``: world-frame vector(s) expressed in body axes.

    :param q: unit quaternion(s), shape (..., 4).
    :param r_world: vector(s) in world coordinates, shape (..., 3).
    :returns: vector(s) in body coordinates, shape (..., 3).
    """
    return np.einsum('...ij,...j->...i', rotation_matrix(q), _as_array(r_world, 3, 'r_world'))
