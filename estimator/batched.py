"""Many ``AttitudeEKF`` filters with different settings run at once on the same inputs (numpy).

``BatchedEKF(settings_list)`` holds ``M`` filters that see the same measurements and differ only
in their numeric settings (noises, initial sigmas, the robustness features' thresholds and time
constants, gravity, magnetic reference). It reproduces ``AttitudeEKF`` set by set (same
equations, same branches; the test checks the estimates to 1e-12): every per-set branch (NIS
gate, rest detected, magnetic disturbance, singular innovation covariance, heading alignment) is
a mask over the sets, never a loop over them. Switches and frames (the bool and string settings
and ``magnetic_declination``) must be equal across the sets.

Layout: the set axis is last and contiguous: ``q`` (4, M), biases (3, M), ``P`` (9, 9, M).
Exact rewrites of the single filter's algebra that save work:

* predict: only the attitude rows of ``F`` differ from the identity, so ``F P F^T`` is
  ``T = F11 P_q + F12 P_g`` for the attitude rows and ``T_q F11^T + T_g F12^T`` for the attitude
  block; ``Q`` is added on the diagonals;
* Joseph's form ``(I - K H) P (I - K H)^T + K R K^T`` is written as
  ``P - K (P H^T)^T - (P H^T) K^T + K S K^T`` (equal for any gain); with the optimal gain of the
  accelerometer and zero-rate updates it is ``P - K (P H^T)^T``; the magnetometer's projected
  gain ``K_q = r3 k^T`` (bias rows zero) makes each term rank one;
* 3x3 inverses by cofactors.

``run_arrays(arrays, settings_list)`` drives the filters the way ``EstimatorCore`` does (first
valid IMU message initialises, then per IMU message ``predict`` + ``update_accel``, per
magnetometer message ``update_mag``); ``load_arrays(bag)`` reads a bag in the replay's order.
"""

from dataclasses import dataclass, fields
import math

import numpy as np

from estimator import quaternion as quat
from estimator.ekf import _dcm, _EXTERNAL_ACCEL_WINDOW, _FRAME_AXES, _MIN_HORIZONTAL_FRACTION, \
    _qmul, _SMALL_ANGLE
from estimator.settings import FilterSettings

IMU, MAG = 0, 1

# Settings that must be equal across the sets (switches, frames, choices).
SHARED_FLOAT_SETTINGS = ('magnetic_declination',)


def _shared_names():
    out = []
    for f in fields(FilterSettings):
        if isinstance(f.default, (bool, str)) or f.name in SHARED_FLOAT_SETTINGS:
            out.append(f.name)
    return tuple(out)


SHARED_SETTINGS = _shared_names()
VARYING_SETTINGS = tuple(f.name for f in fields(FilterSettings) if f.name not in SHARED_SETTINGS)


def _mv(a, x):
    """Return ``a x`` per set: a (i, j, M), x (j, M) -> (i, M)."""
    return np.einsum('ijm,jm->im', a, x)


def _mm(a, b):
    """Return ``a b`` per set: a (i, k, M), b (k, j, M) -> (i, j, M)."""
    return np.einsum('ikm,kjm->ijm', a, b)


def _mmt(a, b):
    """Return ``a b^T`` per set: a (i, k, M), b (j, k, M) -> (i, j, M)."""
    return np.einsum('ikm,jkm->ijm', a, b)


def _skew(p, scale=1.0):
    """Return ``scale [p x]`` per set, (3, 3, M), of vectors (3, M)."""
    x, y, z = scale * p[0], scale * p[1], scale * p[2]
    o = np.zeros_like(x)
    return np.array([[o, -z, y], [z, o, -x], [-y, x, o]])


def _normalized(q):
    return q / np.sqrt(np.einsum('im,im->m', q, q))


def _inv_spd3(s):
    """Return (inverse (3, 3, M), ok (M,)) of symmetric 3x3 matrices by cofactors.

    ``ok`` is False where the determinant is not positive and finite (the single filter's
    ``singular_innovation_covariance``); the inverse there is garbage (finite).
    """
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e = s[1, 1], s[1, 2]
    f = s[2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    det = a * c00 + b * c01 + c * c02
    ok = (det > 0.0) & np.isfinite(det)
    safe = np.where(ok, det, 1.0)
    c12 = b * c - a * e
    inv = np.array([
        [c00, c01, c02],
        [c01, a * f - c * c, c12],
        [c02, c12, a * d - b * b],
    ])
    inv /= safe
    return inv, ok


def _sym(p):
    p += p.transpose(1, 0, 2)
    p *= 0.5
    return p


class BatchedEKF:
    """``M`` quaternion indirect Kalman filters with different numeric settings, one input.

    :param settings_list: ``FilterSettings`` per set (non-empty); the settings named in
        ``SHARED_SETTINGS`` must be equal in all of them.
    :raises ValueError: on an empty list, a non-``FilterSettings`` item or differing shared
        settings.
    """

    def __init__(self, settings_list):
        settings_list = list(settings_list)
        if not settings_list:
            raise ValueError('settings_list must not be empty')
        for s in settings_list:
            if not isinstance(s, FilterSettings):
                raise ValueError(f'settings must be FilterSettings, got {type(s).__name__}')
        s0 = settings_list[0]
        for name in SHARED_SETTINGS:
            v0 = getattr(s0, name)
            for s in settings_list[1:]:
                if getattr(s, name) != v0:
                    raise ValueError(f'{name} must be equal in all parameter sets '
                                     f'({v0!r} != {getattr(s, name)!r})')
        self.settings_list = settings_list
        self.M = len(settings_list)
        self._s = s0
        v = {name: np.array([float(getattr(s, name)) for s in settings_list])
             for name in VARYING_SETTINGS}
        self._v = v
        up, north, east = (np.array(x) for x in _FRAME_AXES[s0.world_frame])
        self._up = up
        self._up_z = float(up[2])  # up is +-e_z in every frame
        self._g_z = v['gravity'] * self._up_z  # (M,) world gravity reaction along z
        d = s0.magnetic_declination
        self._mag_north = math.cos(d) * north + math.sin(d) * east
        self._R_accel = v['accel_noise'] ** 2
        self._R_mag = v['mag_noise'] ** 2
        self._R_zero = v['zero_rate_noise'] ** 2
        self._qg = 0.25 * v['gyro_noise'] ** 2
        self._qbg = v['gyro_bias_noise'] ** 2
        self._qba = v['accel_bias_noise'] ** 2
        self._lp_on = v['accel_lowpass_time_constant'] > 0.0
        self._lp_tau = np.where(self._lp_on, v['accel_lowpass_time_constant'], 1.0)
        self._mag_gating = (v['mag_norm_tolerance'] > 0.0) | (v['mag_dip_tolerance'] > 0.0) | (
            (v['mag_reference_time_constant'] > 0.0) & s0.learn_magnetic_reference)
        self._heading_sigma_differs = v['initial_heading_sigma'] != v['initial_attitude_sigma']
        self._eye3 = np.eye(3)[:, :, None]
        self.reset()

    # ---------------------------------------------------------------- state

    def reset(self):
        """Return every set to the uninitialised state."""
        m = self.M
        self.initialized = False
        self._q = np.zeros((4, m))
        self._q[3] = 1.0
        self._bg = np.zeros((3, m))
        self._ba = np.zeros((3, m))
        self._P = self._initial_covariance()
        self._gyro_prev = None
        self._aligned = np.zeros(m, dtype=bool)
        self._time = 0.0
        self._last_accel_time = None
        self._lp_gyro = None
        self._lp_accel = None
        self._rest_gyro_ok = np.zeros(m, dtype=bool)
        self._rest_time = np.zeros(m)
        self._at_rest = np.zeros(m, dtype=bool)
        self._accel_world_lp = None
        self._hist = np.zeros((_EXTERNAL_ACCEL_WINDOW, 3, m))
        self._n_innovations = 0
        self._disturbed_since = np.full(m, np.nan)
        self._ref_samples = np.ones(m)
        self._last_mag_time = np.full(m, np.nan)
        if self._s.learn_magnetic_reference:
            self._ref_known = np.zeros(m, dtype=bool)
            self._strength = np.zeros(m)
            self._dip = np.zeros(m)
        else:
            self._ref_known = np.ones(m, dtype=bool)
            self._strength = self._v['magnetic_field_strength'].copy()
            self._dip = self._v['magnetic_dip'].copy()
        self._update_mag_reference()

    def _initial_covariance(self):
        v = self._v
        p = np.zeros((9, 9, self.M))
        diag = ((0.5 * v['initial_attitude_sigma']) ** 2, v['initial_gyro_bias_sigma'] ** 2,
                v['initial_accel_bias_sigma'] ** 2)
        for i in range(9):
            p[i, i] = diag[i // 3]
        return p

    def _update_mag_reference(self):
        self._m_world = self._strength * (
            np.cos(self._dip) * self._mag_north[:, None] - np.sin(self._dip) * self._up[:, None])

    def _flip_sign(self, q):
        if self._s.sign_flip:
            q = np.where(q[3] < 0.0, -q, q)
        return q

    @property
    def q(self):
        """Return the attitudes ``[x, y, z, w]`` per set, shape (M, 4)."""
        return self._q.T.copy()

    @property
    def P(self):
        """Return the error covariances per set, shape (M, 9, 9)."""
        return self._P.transpose(2, 0, 1).copy()

    @property
    def gyro_bias(self):
        """Return the gyro bias estimates per set, rad/s, body axes, shape (M, 3)."""
        return self._bg.T.copy()

    @property
    def accel_bias(self):
        """Return the accelerometer bias estimates per set, m/s^2, body axes, shape (M, 3)."""
        return self._ba.T.copy()

    @property
    def at_rest(self):
        """Return the rest state per set, shape (M,) bool."""
        return self._at_rest.copy()

    # ------------------------------------------------------------ initialisation

    def initialize(self, accel, mag=None):
        """Set every set's attitude from one accelerometer (and magnetometer) sample.

        As ``AttitudeEKF.initialize``; the attitude is the same in every set, ``P0`` and the
        heading sigma are the set's.

        :param accel: accelerometer reading in m/s^2, body axes, shape (3,), finite, non-zero.
        :param mag: magnetometer reading in T, body axes, shape (3,), or None.
        :raises ValueError: on a non-finite or zero ``accel``.
        """
        a = np.asarray(accel, dtype=float).reshape(3)
        if not np.all(np.isfinite(a)):
            raise ValueError(f'accel must be finite, got {a!r}')
        norm = float(np.linalg.norm(a))
        if norm < 1e-9:
            raise ValueError('accel must be non-zero to give the tilt')
        gyro_prev = self._gyro_prev
        self.reset()
        self._gyro_prev = gyro_prev
        r3 = a / norm
        m = self.M
        q = None
        r3m = np.repeat(r3[:, None], m, axis=1)
        if mag is not None and self._s.use_mag:
            mm = np.repeat(np.asarray(mag, dtype=float).reshape(3)[:, None], m, axis=1)
            qt, ok = self._triad(r3m, mm)
            if ok[0]:
                q = qt
                self._aligned[:] = True
                if self._s.learn_magnetic_reference:
                    self._learn_mag_reference(r3m, mm, np.ones(m, dtype=bool))
        if q is None:
            z_b = r3 * self._up[2]
            roll = math.atan2(z_b[1], z_b[2])
            pitch = math.asin(min(1.0, max(-1.0, -z_b[0])))
            q = np.repeat(np.asarray(quat.from_euler(roll, pitch, 0.0), dtype=float)[:, None],
                          m, axis=1)
        self._q = self._flip_sign(np.array(q, dtype=float))
        c = _dcm(self._q)
        if not self._aligned[0]:
            self._set_heading_sigma(self._v['initial_heading_sigma'], self._heading_sigma_differs)
        self._lp_accel = np.repeat(a[:, None], m, axis=1)
        self._accel_world_lp = np.einsum('jim,j->im', c, a)
        self._last_accel_time = 0.0
        self.initialized = True

    def _set_heading_sigma(self, sigma, mask):
        """Give the heading error the std ``sigma`` (M,) in the sets of ``mask`` (M,)."""
        if not mask.any():
            return
        vv = _dcm(self._q)[:, 2] * self._up_z  # C up: (3, M)
        outer = vv[:, None] * vv[None]
        proj = self._eye3 - outer
        p = self._P.copy()
        p[0:3, 3:9] = _mm(proj, p[0:3, 3:9])
        p[3:9, 0:3] = p[0:3, 3:9].transpose(1, 0, 2)
        p[0:3, 0:3] = _mm(_mm(proj, p[0:3, 0:3]), proj) + (0.25 * sigma * sigma) * outer
        self._P = np.where(mask, p, self._P)

    def _triad(self, r3, m):
        """Return (TRIAD quaternions (4, M), ok (M,)) of body verticals and fields (3, M)."""
        h = m - np.einsum('im,im->m', m, r3) * r3
        hn = np.sqrt(np.einsum('im,im->m', h, h))
        mn = np.sqrt(np.einsum('im,im->m', m, m))
        ok = (mn != 0.0) & ~(hn < _MIN_HORIZONTAL_FRACTION * mn)
        b2 = h / np.where(ok, hn, 1.0)
        b3 = np.cross(r3, b2, axis=0)
        body = np.stack([r3, b2, b3], axis=1)  # (3, 3, M) columns
        north = self._mag_north
        world = np.column_stack([self._up, north, np.cross(self._up, north)])
        c = np.einsum('ikm,jk->ijm', body, world)
        c = np.where(ok, c, self._eye3)
        q = quat.from_matrix(c.transpose(2, 0, 1)).T
        return q, ok

    def _learn_mag_reference(self, r3, m, mask):
        mn = np.sqrt(np.einsum('im,im->m', m, m))
        dip = np.arcsin(np.clip(-np.einsum('im,im->m', m, r3) / np.where(mask, mn, 1.0),
                                -1.0, 1.0))
        self._strength = np.where(mask, mn, self._strength)
        self._dip = np.where(mask, dip, self._dip)
        self._ref_known = self._ref_known | mask
        self._update_mag_reference()

    # ---------------------------------------------------------------- prediction

    def predict(self, gyro, dt):
        """Propagate every set over one step (as ``AttitudeEKF.predict``).

        :param gyro: raw gyro reading in rad/s, body axes, shape (3,).
        :param dt: time step in s, > 0.
        """
        y = np.asarray(gyro, dtype=float).reshape(3)
        dt = float(dt)
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f'dt must be a finite time step > 0 s, got {dt!r}')
        if not self.initialized:
            self._gyro_prev = y
            return
        s = self._s
        yc = y[:, None]
        if s.integrator == 'exact':
            if s.gyro_step_rate == 'mean' and self._gyro_prev is not None:
                w = (0.5 * (y + self._gyro_prev))[:, None] - self._bg
            else:
                w = yc - self._bg
            q = self._q_exact_step(self._q, w, dt)
        else:
            w = yc - self._bg
            w_prev = w if self._gyro_prev is None else self._gyro_prev[:, None] - self._bg
            q = self._suh3_step(self._q, w, w_prev, dt)
        self._q = self._flip_sign(q)
        self._gyro_prev = y
        self._time += dt
        if s.rest_detection:
            self._rest_gyro_window(y, dt)
        self._propagate_covariance(w, dt)

    def _rest_gyro_window(self, y, dt):
        yc = y[:, None]
        if self._lp_gyro is None:
            self._lp_gyro = np.repeat(yc, self.M, axis=1)
        else:
            a = np.exp(-dt / self._v['rest_filter_time_constant'])
            self._lp_gyro = self._lp_gyro * a + (1.0 - a) * yc
        lp = self._lp_gyro
        thr2 = self._v['rest_gyro_threshold'] ** 2
        d = yc - lp
        self._rest_gyro_ok = (np.einsum('im,im->m', lp, lp) < thr2) & \
            (np.einsum('im,im->m', d, d) < thr2)

    @staticmethod
    def _q_exact_step(q, w, dt):
        rate = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        half = 0.5 * rate * dt
        small = half < 1e-4
        sinc = np.where(small, 0.5 * dt * (1.0 - half * half / 6.0),
                        np.sin(half) / np.where(small, 1.0, rate))
        inc = np.concatenate([w * sinc, np.cos(half)[None]])
        return _normalized(_qmul(q, inc))

    @staticmethod
    def _suh3_step(q, w, w_prev, dt):
        w2 = np.einsum('im,im->m', w, w)
        t2 = dt * dt
        a = 0.75 * dt - w2 * t2 * dt / 48.0
        b = 0.25 * dt
        c = t2 / 24.0
        x = np.cross(w, w_prev, axis=0)
        vec = a * w - b * w_prev - c * x
        p = np.concatenate([vec, (1.0 - w2 * t2 / 6.0 + c * np.einsum('im,im->m', w, w_prev))
                            [None]])
        return _normalized(_qmul(q, p))

    def _propagate_covariance(self, w, dt):
        s = self._s
        p = self._P
        if s.a_matrix_block == 'skew':
            rate2 = np.einsum('im,im->m', w, w)
            theta2 = rate2 * dt * dt
            small = theta2 < _SMALL_ANGLE ** 2
            r2 = np.where(small, 1.0, rate2)
            rate = np.sqrt(r2)
            sn = np.sin(rate * dt)
            s1 = np.where(small, dt * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0)), sn / rate)
            c1 = np.where(small, dt * dt * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0)),
                          (1.0 - np.cos(rate * dt)) / r2)
            s2 = np.where(small, dt ** 3 * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0)),
                          (dt - sn / rate) / r2)
            wx = _skew(w)
            wx2 = _mm(wx, wx)
            f11 = self._eye3 - s1 * wx + c1 * wx2
            f12 = -0.5 * (dt * self._eye3 - c1 * wx + s2 * wx2)
            t = _mm(f11, p[0:3]) + _mm(f12, p[3:6])  # (3, 9, M): attitude rows of F P
            pqq = _mmt(t[:, 0:3], f11) + _mmt(t[:, 3:6], f12)
        else:
            t = p[0:3] - (0.5 * dt) * p[3:6]
            pqq = t[:, 0:3] - (0.5 * dt) * t[:, 3:6]
        p[0:3, 3:9] = t[:, 3:9]
        p[3:9, 0:3] = t[:, 3:9].transpose(1, 0, 2)
        p[0:3, 0:3] = pqq
        if s.process_noise == 'continuous':
            q11 = self._qg * dt + self._qbg * dt ** 3 / 12.0
            q12 = -0.25 * self._qbg * dt * dt
            q22 = self._qbg * dt
            q33 = self._qba * dt
        else:
            q11, q12, q22, q33 = self._qg, 0.0, self._qbg, self._qba
        for i in range(3):
            p[i, i] += q11
            p[3 + i, 3 + i] += q22
            p[6 + i, 6 + i] += q33
            if s.process_noise == 'continuous':
                p[i, 3 + i] += q12
                p[3 + i, i] += q12

    # ------------------------------------------------------------------- updates

    def _apply(self, dx, mask):
        """Fold ``dx`` (9, M) into the nominal states of the sets in ``mask``."""
        q = _normalized(_qmul(self._q, np.concatenate([dx[0:3], np.ones((1, self.M))])))
        self._q = np.where(mask, self._flip_sign(q), self._q)
        self._bg = np.where(mask, self._bg + dx[3:6], self._bg)
        self._ba = np.where(mask, self._ba + dx[6:9], self._ba)

    @staticmethod
    def _inverse_s(s):
        """Return (S^-1 (3, 3, M), ok (M,)) of the symmetrised innovation covariances."""
        return _inv_spd3(_sym(s))

    def _joseph_update(self, innovation, pht, s_inv, blocks, r, mask):
        """Apply ``K = P H^T S^-1`` with Joseph's form in the sets of ``mask``.

        ``(I - K H) P (I - K H)^T + K R K^T`` is formed as the single filter forms it (first
        ``I - K H``), but only over the column blocks of ``H`` that are not zero.

        :param blocks: ``{block: H block (3, 3, M) or None for the identity}``, block 0, 1 or
            2 = attitude, gyro bias, accelerometer bias columns.
        :param r: measurement covariance (3, 3, M).
        """
        p = self._P
        k = _mm(pht, s_inv)  # (9, 3, M)
        cols = {}
        for b, hb in blocks.items():
            c = -k if hb is None else -_mm(k, hb)
            for i in range(3):
                c[3 * b + i, i] += 1.0
            cols[b] = c
        t = np.zeros_like(p)
        for b in range(3):
            if b in cols:
                t += _mm(cols[b], p[3 * b:3 * b + 3])
            else:
                t[3 * b:3 * b + 3] += p[3 * b:3 * b + 3]
        p_new = _mmt(_mm(k, r), k)
        for b in range(3):
            if b in cols:
                p_new += _mmt(t[:, 3 * b:3 * b + 3], cols[b])
            else:
                p_new[:, 3 * b:3 * b + 3] += t[:, 3 * b:3 * b + 3]
        self._P = np.where(mask, _sym(p_new), p)
        self._apply(_mv(k, innovation), mask)

    def update_accel(self, accel):
        """Correct tilt and accelerometer bias with one sample in every set.

        :param accel: accelerometer reading in m/s^2, body axes, shape (3,), finite.
        :returns: (nis (M,), accepted (M,) bool).
        """
        m = self.M
        if not self.initialized:
            return np.full(m, np.nan), np.zeros(m, dtype=bool)
        y = np.asarray(accel, dtype=float).reshape(3)
        s = self._s
        v = self._v
        dt = self._time - self._last_accel_time
        self._last_accel_time = self._time
        yc = np.repeat(y[:, None], m, axis=1)
        if s.rest_detection:
            self._rest_accel_window(yc, dt)
        if self._lp_on.any():
            c = _dcm(self._q)
            a = np.exp(-dt / self._lp_tau)
            lp = self._accel_world_lp * a + (1.0 - a) * np.einsum('jim,jm->im', c, yc)
            self._accel_world_lp = np.where(self._lp_on, lp, self._accel_world_lp)
            yc = np.where(self._lp_on, _mv(c, lp), yc)
        c_g = _dcm(self._q)[:, 2] * self._g_z  # C(q) g, (3, M)
        innovation = yc - (c_g + self._ba)
        hq = _skew(c_g, 2.0)
        p = self._P
        pht = _mmt(p[:, 0:3], hq) + p[:, 6:9]  # (9, 3, M)
        s_mat = _mm(hq, pht[0:3]) + pht[6:9]
        r = np.zeros((3, 3, m))
        for i in range(3):
            r[i, i] = self._R_accel
        if s.adaptive_external_accel:
            r = self._adapt_external_accel(innovation, s_mat, r)
        s_inv, ok = self._inverse_s(s_mat + r)
        nis = np.einsum('im,ijm,jm->m', innovation, s_inv, innovation)
        gate = v['accel_nis_gate']
        accepted = ok & ~((gate > 0.0) & (nis > gate))
        self._joseph_update(innovation, pht, s_inv, {0: hq, 2: None}, r, accepted)
        return np.where(ok, nis, np.nan), accepted

    def _rest_accel_window(self, yc, dt):
        v = self._v
        a = np.exp(-dt / v['rest_filter_time_constant'])
        self._lp_accel = self._lp_accel * a + (1.0 - a) * yc
        d = yc - self._lp_accel
        still = self._rest_gyro_ok & (np.einsum('im,im->m', d, d) <
                                      v['rest_accel_threshold'] ** 2)
        self._rest_time = np.where(still, self._rest_time + dt, 0.0)
        self._at_rest = (self._rest_time > 0.0) & (self._rest_time >= v['rest_min_duration'])
        if self._lp_gyro is not None and self._at_rest.any():
            p = self._P
            pht = p[:, 3:6]
            r = np.zeros((3, 3, self.M))
            for i in range(3):
                r[i, i] = self._R_zero
            s_inv, ok = self._inverse_s(p[3:6, 3:6] + r)
            self._joseph_update(self._lp_gyro - self._bg, pht.copy(), s_inv, {1: None}, r,
                                self._at_rest & ok)

    def _adapt_external_accel(self, innovation, hph, r):
        hist = self._hist
        n = hist.shape[0]
        hist[self._n_innovations % n] = innovation
        self._n_innovations += 1
        if self._n_innovations < n:
            return r
        u = np.einsum('kim,kjm->mij', hist, hist) / n
        s0 = (hph + r).transpose(2, 0, 1)  # (M, 3, 3)
        lam, vec = np.linalg.eigh(u)
        mu = np.einsum('mij,mik,mkj->mj', vec, s0, vec)
        excess = lam - mu
        detected = excess.max(axis=1) >= self._v['external_accel_gamma']
        pos = np.where(excess > 0.0, excess, 0.0)
        r_ext = np.einsum('mik,mk,mjk->ijm', vec, pos, vec)
        return r + r_ext * detected

    def update_mag(self, mag):
        """Correct the heading (only) with one magnetometer sample in every set.

        :param mag: magnetometer reading in T, body axes, shape (3,), finite.
        :returns: (accepted (M,) bool, mag_disturbed (M,) bool).
        """
        m = self.M
        none = np.zeros(m, dtype=bool)
        if not self.initialized or not self._s.use_mag:
            return none, none
        y = np.asarray(mag, dtype=float).reshape(3)
        yc = np.repeat(y[:, None], m, axis=1)
        r3 = _dcm(self._q)[:, 2] * self._up_z
        accepted = np.zeros(m, dtype=bool)
        todo = self._aligned.copy()
        if not self._aligned.all():
            na = ~self._aligned
            q_t, ok = self._triad(r3, yc)
            ok &= na
            q_t = np.where(np.einsum('im,im->m', q_t, self._q) < 0.0, -q_t, q_t)
            self._q = np.where(ok, self._flip_sign(q_t), self._q)
            self._aligned |= ok
            self._set_heading_sigma(self._v['initial_attitude_sigma'],
                                    ok & self._heading_sigma_differs)
            learn = ok & ~self._ref_known
            if learn.any():
                self._learn_mag_reference(r3, yc, learn)
            self._ref_samples = np.where(ok, 1.0, self._ref_samples)
            accepted |= ok
        yn = math.sqrt(float(y @ y))
        unknown = todo & ~self._ref_known
        if unknown.any():
            if yn == 0.0:
                todo &= ~unknown
            else:
                self._learn_mag_reference(r3, yc, unknown)
        skip = np.zeros(m, dtype=bool)
        gating = todo & self._mag_gating
        if gating.any() and yn != 0.0:
            skip = self._mag_disturbance(y, yn, r3, gating)
        todo &= ~skip
        if todo.any():
            accepted |= self._mag_correct(yc, r3, todo)
        return accepted, skip

    def _mag_disturbance(self, y, yn, r3, gating):
        """Return the sets (M,) whose sample is skipped as disturbed (as ``AttitudeEKF``)."""
        v = self._v
        t = self._time
        dip = np.arcsin(np.clip(-(y @ r3) / yn, -1.0, 1.0))
        ntol, dtol = v['mag_norm_tolerance'], v['mag_dip_tolerance']
        disturbed = ((ntol > 0.0) & (np.abs(yn - self._strength) > ntol * self._strength)) | (
            (dtol > 0.0) & (np.abs(dip - self._dip) > dtol))
        quiet = gating & ~disturbed
        tau = v['mag_reference_time_constant']
        learn = quiet & (tau > 0.0) & self._s.learn_magnetic_reference
        n = np.where(learn, self._ref_samples + 1.0, self._ref_samples)
        self._ref_samples = n
        lmt = self._last_mag_time
        dt = np.where(np.isnan(lmt), 0.0, t - np.where(np.isnan(lmt), t, lmt))
        a = np.maximum(1.0 / n, 1.0 - np.exp(-dt / np.where(tau > 0.0, tau, 1.0)))
        self._strength = np.where(learn, self._strength + a * (yn - self._strength),
                                  self._strength)
        self._dip = np.where(learn, self._dip + a * (dip - self._dip), self._dip)
        bad = gating & disturbed
        since = np.where(bad & np.isnan(self._disturbed_since), t, self._disturbed_since)
        timeout = v['mag_disturbance_timeout']
        renew = bad & (timeout > 0.0) & (t - since >= timeout)
        self._strength = np.where(renew, yn, self._strength)
        self._dip = np.where(renew, dip, self._dip)
        if learn.any() or renew.any():
            self._update_mag_reference()
        self._ref_samples = np.where(renew, 1.0, self._ref_samples)
        self._disturbed_since = np.where(quiet | renew, np.nan, since)
        skip = bad & ~renew
        self._last_mag_time = np.where(quiet | skip, t, self._last_mag_time)
        return skip

    def _mag_correct(self, yc, r3, mask):
        """Apply the heading-only update in the sets of ``mask``; return the applied sets."""
        p = self._P
        c_m = _mv(_dcm(self._q), self._m_world)
        hq = _skew(c_m, 2.0)
        pht = _mmt(p[:, 0:3], hq)  # (9, 3, M)
        s_mat = _mm(hq, pht[0:3])
        for i in range(3):
            s_mat[i, i] += self._R_mag
        s_mat = _sym(s_mat)
        s_inv, ok = _inv_spd3(s_mat)
        mask = mask & ok
        innovation = yc - c_m
        kq = _mm(pht[0:3], s_inv)  # attitude rows of the optimal gain (3, 3, M)
        k = np.einsum('im,ijm->jm', r3, kq)  # K_q = r3 k^T
        vv = np.einsum('jlm,lm->jm', pht, k)  # (9, M): K H P = r3 vv^T
        sk = np.einsum('im,ijm,jm->m', k, s_mat, k)  # k^T S k
        p_new = p.copy()
        p_new[0:3] -= r3[:, None] * vv[None]
        p_new[:, 0:3] -= vv[:, None] * r3[None]
        p_new[0:3, 0:3] += sk * (r3[:, None] * r3[None])
        self._P = np.where(mask, _sym(p_new), p)
        dx = np.zeros((9, self.M))
        dx[0:3] = r3 * (np.einsum('im,im->m', k, innovation) * mask)
        self._apply(dx, mask)
        return mask


# ------------------------------------------------------------------------------ driving

@dataclass
class BagArrays:
    """A bag's inputs in the replay's order, and its ground truth.

    :param kinds: (N,) int8, 0 = IMU, 1 = magnetometer, in header-stamp order (ties: bag order).
    :param stamps_ns: (N,) int64 header stamps.
    :param values: (N, 6) float: gyro rad/s and accel m/s^2 (IMU) or the field in T (mag, the
        first three columns).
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
    """Read a bag's IMU, magnetometer and ground-truth messages (``replay``'s order).

    :param path: the bag folder.
    :returns: ``BagArrays``.
    :raises BagError: when the bag cannot be read or has no IMU topic.
    """
    from pathlib import Path

    from estimator import replay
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


def estimate_events(arrays):
    """Return the event indices that yield an estimate (as ``EstimatorCore``), (E,) int.

    An IMU event with finite values yields one from the first with a non-zero accelerometer
    reading on (that one initialises); which events these are does not depend on the settings.
    """
    k, v = arrays.kinds, arrays.values
    imu = (k == IMU) & np.all(np.isfinite(v), axis=1)
    norm = np.linalg.norm(np.where(np.isfinite(v[:, 3:6]), v[:, 3:6], 0.0), axis=1)
    start = np.flatnonzero(imu & (norm >= 1e-9))
    if not len(start):
        return np.zeros(0, dtype=np.int64)
    idx = np.flatnonzero(imu)
    return idx[idx >= start[0]]


def run_arrays(arrays, settings_list, record=None, progress=None, dtype=float):
    """Run ``M`` settings over a bag's inputs as ``EstimatorCore`` would; return estimates.

    :param arrays: ``BagArrays``.
    :param settings_list: ``FilterSettings`` per set (see ``BatchedEKF``).
    :param record: indices into ``estimate_events(arrays)`` whose estimates to keep (sorted,
        unique), or None for all.
    :param progress: a callable ``f(n_events_done)`` called now and then, or None.
    :param dtype: of the result (``np.float32`` halves its memory).
    :returns: (R, 4, M) ``dtype``: the attitudes x, y, z, w of the recorded estimates per set.
    """
    ekf = BatchedEKF(settings_list)
    est = estimate_events(arrays)
    keep = np.zeros(len(arrays.kinds), dtype=bool)
    if record is None:
        keep[est] = True
    else:
        keep[est[np.asarray(record, dtype=np.int64)]] = True
    out = np.empty((int(keep.sum()), 4, ekf.M), dtype=dtype)
    kinds = arrays.kinds.tolist()
    stamps = arrays.stamps_ns.tolist()
    vals = arrays.values
    finite = np.all(np.isfinite(vals), axis=1).tolist()
    keep_l = keep.tolist()
    pending_mag = None
    last_t = None
    j = 0
    use_mag = ekf._s.use_mag
    for i in range(len(kinds)):
        if not finite[i]:
            continue
        v = vals[i]
        if kinds[i] == IMU:
            t = stamps[i]
            if not ekf.initialized:
                if np.linalg.norm(v[3:6]) < 1e-9:
                    continue
                ekf.initialize(v[3:6], pending_mag if use_mag else None)
                last_t = t
            else:
                dt_ns = t - last_t
                if dt_ns > 0:
                    ekf.predict(v[0:3], dt_ns * 1e-9)
                    last_t = t
                ekf.update_accel(v[3:6])
            if keep_l[i]:
                out[j] = ekf._q
                j += 1
        else:
            if not ekf.initialized:
                pending_mag = v[0:3].copy()
            elif use_mag:
                ekf.update_mag(v[0:3])
        if progress is not None and i % 4096 == 4095:
            progress(4096)
    if progress is not None:
        progress(len(kinds) % 4096)
    return out[:j]
