"""The IMU's mounting in the vehicle body, and the output frames (numpy only, no ROS).

The filter estimates the orientation of the IMU's own frame (the IMU message's frame_id) in
the world. A vehicle wants its body frame's (``base_link``). The mounting is the IMU's
orientation in the body, ``q_bi`` (x, y, z, w; the rotation of the TF transform
``base_link -> imu_link``): ``v_body = R(q_bi) v_imu`` with ``R(q) = C(q)^T`` of
:mod:`estimator.quaternion`. Then the body's orientation in the world is
``q_wb = q_wi (x) q_bi^-1`` (Hamilton's product, as tf2 composes), body vectors are
``R(q_bi)`` times IMU vectors and their covariances ``R Sigma R^T``.

The orientation covariance of the outputs is about the world's fixed x, y, z axes (see
``core.ImuEstimate``): an error rotation ``exp(d)`` applied on the world side of ``q_wi`` is
the same rotation on the world side of ``q_wb``, so that covariance is the same for the IMU
and for the body; only body-axis quantities (the gyro and accelerometer readings and their
covariances) are rotated. The node and the replay both apply :class:`Mounting` to their
outputs, so they publish the same values.
"""

from dataclasses import replace

import numpy as np

from estimator import quaternion as qm

IDENTITY = (0.0, 0.0, 0.0, 1.0)
DEFAULT_BODY_FRAME = 'base_link'
# The mounting quaternion is normalised (as written, 0.7071 0 0 0.7071 is not quite unit); one
# of smaller norm than this has no direction and is refused.
MIN_NORM = 1e-6
# World frame ids when world_frame_id is empty (REP 103/105: ENU is the ROS default; other
# conventions carry a suffix, like imu_link_ned).
WORLD_FRAME_IDS = {'enu': 'world', 'ned': 'world_ned', 'nwu': 'world_nwu'}


def mounting_quaternion(quaternion=IDENTITY, rpy=(0.0, 0.0, 0.0)):
    """Return the mounting ``q_bi`` (4,) from the parameters, normalised.

    :param quaternion: x, y, z, w of the IMU's orientation in the body (normalised here).
    :param rpy: the same as roll, pitch, yaw in rad about the body's fixed x, y, z axes.
    :raises ValueError: on a non-unit quaternion, non-finite values, or both forms set.
    """
    q = np.asarray(quaternion, dtype=float)
    e = np.asarray(rpy, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError('the mounting quaternion must be 4 finite numbers x y z w, got '
                         f'{quaternion!r}')
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise ValueError(f'the mounting angles must be 3 finite angles in rad, got {rpy!r}')
    norm = float(np.linalg.norm(q))
    if norm < MIN_NORM:
        raise ValueError('the mounting quaternion (mounting_qx, mounting_qy, mounting_qz, '
                         f'mounting_qw) must not be zero, got norm {norm:.6g}')
    q = q / norm
    has_q = not np.allclose(np.abs(q), np.abs(IDENTITY), atol=1e-12)
    has_rpy = bool(np.any(e != 0.0))
    if has_q and has_rpy:
        raise ValueError('set the mounting as a quaternion (mounting_qx .. mounting_qw) or as '
                         'angles (mounting_roll, mounting_pitch, mounting_yaw), not both')
    if has_rpy:
        q = qm.from_euler(*e)
    return q


def world_frame_id(world_frame, frame_id=''):
    """Return the world frame's frame_id: ``frame_id`` when set, else one that names the frame.

    :param world_frame: ``enu``, ``ned`` or ``nwu``.
    :param frame_id: the ``world_frame_id`` parameter ('' = follow ``world_frame``).
    """
    if frame_id:
        return frame_id
    try:
        return WORLD_FRAME_IDS[world_frame]
    except KeyError:
        raise ValueError(f'unknown world frame {world_frame!r}') from None


def _rotate(r, v):
    """Return ``r @ v`` for vectors ``v`` (..., 3) (for rows ``V``: ``V r^T``), element-wise.

    The same operations in the same order for any leading shape, so that one estimate and a
    batch of them (node and replay, the replay's two paths) give bit-identical results.
    """
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([r[i, 0] * x + r[i, 1] * y + r[i, 2] * z for i in range(3)], axis=-1)


class Mounting:
    """Turns the IMU-frame outputs of the filter into the body frame's.

    :param q_bi: the IMU's orientation in the body, x y z w, (4,) unit (identity: none).
    :param body_frame_id: frame_id of the outputs; '' = the IMU message's frame_id without a
        mounting, ``base_link`` with one.
    """

    def __init__(self, q_bi=IDENTITY, body_frame_id=''):
        """Check and store the mounting; see the class docstring."""
        self.q_bi = mounting_quaternion(q_bi)
        self.is_identity = bool(np.allclose(np.abs(self.q_bi), np.abs(IDENTITY), atol=1e-12))
        self._q_ib = qm.inverse(self.q_bi)
        self.r_bi = qm.rotation_matrix(self.q_bi).T  # v_body = r_bi @ v_imu
        self.body_frame_id = body_frame_id or (DEFAULT_BODY_FRAME if not self.is_identity
                                               else '')

    @classmethod
    def from_settings(cls, node_settings):
        """Return the mounting of ``NodeSettings`` (``mounting_*``, ``body_frame_id``)."""
        ns = node_settings
        q = mounting_quaternion((ns.mounting_qx, ns.mounting_qy, ns.mounting_qz, ns.mounting_qw),
                                (ns.mounting_roll, ns.mounting_pitch, ns.mounting_yaw))
        return cls(q, ns.body_frame_id)

    def frame_id(self, imu_frame_id):
        """Return the output frame_id for an IMU message of frame ``imu_frame_id``."""
        return self.body_frame_id or imu_frame_id

    def orientation(self, q_wi):
        """Return ``q_wb``, the body's orientation in the world, of the IMU's ``q_wi`` (..., 4)."""
        if self.is_identity:
            return np.asarray(q_wi, dtype=float)
        return qm.multiply(q_wi, self._q_ib)

    def vectors(self, v_imu):
        """Return vectors in IMU axes, shape (..., 3), in body axes."""
        if self.is_identity:
            return np.asarray(v_imu, dtype=float)
        return _rotate(self.r_bi, np.asarray(v_imu, dtype=float))

    def covariances(self, cov_imu):
        """Return row-major (..., 9) covariances of IMU-axis vectors in body axes, R S R^T.

        A covariance whose first element is -1 (the message's "not provided") is kept.
        """
        c = np.asarray(cov_imu, dtype=float)
        if self.is_identity:
            return c
        m = c.reshape(c.shape[:-1] + (3, 3))
        mrt = _rotate(self.r_bi, m)  # M R^T (_rotate maps the rows)
        out = np.swapaxes(_rotate(self.r_bi, np.swapaxes(mrt, -1, -2)), -1, -2)  # R M R^T
        out = out.reshape(c.shape)
        keep = c[..., 0] == -1.0
        return np.where(keep[..., None], c, out)

    def estimate(self, est):
        """Return a ``core.ImuEstimate`` in the body frame (frame_id, orientation, readings)."""
        fid = self.frame_id(est.frame_id)
        if self.is_identity:
            return est if fid == est.frame_id else replace(est, frame_id=fid)
        return replace(
            est, frame_id=fid, orientation=self.orientation(est.orientation),
            angular_velocity=self.vectors(est.angular_velocity),
            angular_velocity_covariance=self.covariances(est.angular_velocity_covariance),
            linear_acceleration=self.vectors(est.linear_acceleration),
            linear_acceleration_covariance=self.covariances(
                est.linear_acceleration_covariance))

    def output_rows(self, values, frame_ids):
        """Return replay output rows and frame ids in the body frame.

        :param values: (m, 37) output Imu fields in CDR order (orientation 0:4, its covariance
            4:13, gyro 13:16, gyro covariance 16:25, accel 25:28, accel covariance 28:37).
        :param frame_ids: the m IMU frame_ids.
        :returns: ``(values, frame_ids)``, new arrays when anything changes.
        """
        ids = [self.body_frame_id] * len(frame_ids) if self.body_frame_id else list(frame_ids)
        if self.is_identity or not len(values):
            return values, ids
        v = np.array(values, dtype=float)
        v[:, 0:4] = self.orientation(v[:, 0:4])
        for vec, cov in ((13, 16), (25, 28)):
            v[:, vec:vec + 3] = self.vectors(v[:, vec:vec + 3])
            v[:, cov:cov + 9] = self.covariances(v[:, cov:cov + 9])
        return v, ids
