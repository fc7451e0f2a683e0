"""Many ``AttitudeEKF`` filters with different settings run at once on the same inputs (numpy).

``BatchedEKF(settings_list)`` holds ``M`` filters that see the same measurements and differ only
in their numeric settings (noises, initial sigmas, the robustness features' thresholds and time
constants, gravity, magnetic reference). It reproduces ``AttitudeEKF`` set by set (same
equations, same branches; the test checks the estimates to 1e-12): every per-set branch (NIS
gate, rest detected, magnetic disturbance, singular innovation covariance, heading alignment,
small-angle series) is a mask over the sets, never a loop over them. When every set takes the
same branch (the common case) the step runs unmasked, in place; otherwise the sets are merged
with the mask. Switches and frames (the bool and string settings and ``magnetic_declination``)
must be equal across the sets; a numeric setting with one value in all sets is held as a
Python float (so that, e.g., the rest detector's low-passes are computed once for all sets).

Layout: the set axis is last and contiguous: ``q`` (4, M), biases (6, M), ``P`` (9, 9, M).
Exact rewrites of the single filter's algebra that save work (equal up to rounding):

* predict: only the attitude rows of ``F`` differ from the identity, so the attitude rows of
  ``F P`` are ``T = [F11 F12] P[0:6]`` and the attitude block of ``F P F^T`` is
  ``T[:, 0:6] [F11 F12]^T``; the bias rows are mirrored, ``Q`` is added on its diagonals;
* updates: with ``G = (P H^T)^T`` (3, 9) and the optimal gain ``K = G^T S^-1`` (accelerometer
  and zero-rate updates), Joseph's form ``(I - K H) P (I - K H)^T + K R K^T`` equals
  ``P - G^T S^-1 G``; only its upper block triangle is formed, the rest is mirrored. The
  magnetometer's projected gain ``K_q = r3 k^T`` (bias rows zero) makes it
  ``P - r3 v^T - v r3^T + (k^T S k) r3 r3^T`` with ``v = G^T k``: attitude rows and columns
  only;
* 3x3 inverses by cofactors (cross products of the rows).

``run_arrays(arrays, settings_list)`` drives the filters the way ``EstimatorCore`` does (first
valid IMU message initialises, then per IMU message ``predict`` + ``update_accel``, per
magnetometer message ``update_mag``); ``load_arrays(bag)`` reads a bag in the replay's order.
"""

from dataclasses import dataclass, fields
import math

import numpy as np

from estimator import quaternion as quat
from estimator.ekf import _EXTERNAL_ACCEL_WINDOW, _FRAME_AXES, _MIN_HORIZONTAL_FRACTION, \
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

# Rows i, i + 1, i + 2 (mod 3) of a 3-vector are the slices [0:3], [1:4], [2:5] of x[_R5].
_R5 = np.array([0, 1, 2, 0, 1])
# [p x] as items of the flattened 3x3 matrix: destination, source component, sign.
_SKEW_DST = np.array([1, 2, 3, 5, 6, 7])
_SKEW_SRC = np.array([2, 1, 2, 0, 1, 0])
_SKEW_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])[:, None]
# Small-angle series of F's coefficients s1, c1, s2 (the single filter's):
# coef = dt^(1, 2, 3) (b - theta2 / c (1 - theta2 / d)).
_SER_B = np.array([[1.0], [0.5], [1.0 / 6.0]])
_SER_C = np.array([[6.0], [24.0], [120.0]])
_SER_D = np.array([[20.0], [30.0], [42.0]])


def _block_mirror_indices():
    """Return (upper, lower) flat indices of the off-diagonal items inside P's 3x3 blocks."""
    up, low = [], []
    for b in range(3):
        for i in range(3):
            for j in range(i + 1, 3):
                up.append(9 * (3 * b + i) + 3 * b + j)
                low.append(9 * (3 * b + j) + 3 * b + i)
    return np.array(up), np.array(low)


_BLOCK_UP, _BLOCK_LOW = _block_mirror_indices()
_QQ_UP, _QQ_LOW = _BLOCK_UP[0:3], _BLOCK_LOW[0:3]


def _uniform(a):
    """Return ``a`` (M,) as a float when all its items are equal, else ``a``."""
    return float(a[0]) if np.all(a == a[0]) else a


def _exp(x):
    """Return ``exp(x)`` of a float (math) or an array (numpy)."""
    return math.exp(x) if isinstance(x, float) else np.exp(x)


def _cross(a, b):
    """Return ``a x b`` along the first axis (length 3) of broadcastable arrays."""
    a5 = a[_R5]
    b5 = b[_R5]
    out = a5[1:4] * b5[2:5]
    out -= a5[2:5] * b5[1:4]
    return out


def _dot3(a, b):
    """Return ``a . b`` along the first axis (length 3): ``a0 b0 + a1 b1 + a2 b2``."""
    p = a * b
    out = p[0] + p[1]
    out += p[2]
    return out


def _skew(p):
    """Return ``[p x]`` per set, (3, 3, M), of vectors (3, M)."""
    out = np.zeros((9,) + p.shape[1:])
    out[_SKEW_DST] = p[_SKEW_SRC] * _SKEW_SIGN
    return out.reshape((3, 3) + p.shape[1:])


def _dcm(q):
    """Return ``C(q)`` (3, 3, M) of unit quaternions (4, M) (the single filter's formulas)."""
    e = q[0:3]
    d = e + e
    c = d[:, None] * e[None]  # 2 e_i e_j
    ne = d * q[3]  # 2 eta e
    c9 = c.reshape(9, -1)
    dg = c9[[0, 4, 8, 0, 4]]  # 2 e_i^2
    s = dg[1:4] + dg[2:5]
    np.subtract(1.0, s, out=c9[0::4])  # 1 - 2 (e_j^2 + e_k^2)
    c9[1] += ne[2]
    c9[2] -= ne[1]
    c9[3] -= ne[2]
    c9[5] += ne[0]
    c9[6] += ne[1]
    c9[7] -= ne[0]
    return c


def _dcm_col2(q):
    """Return the third column of ``C(q)`` (3, M): ``C e_z``."""
    e = q[0:3]
    d = e + e
    t = d * e[2]  # 2 e_i e_3
    ne = d[0:2] * q[3]
    out = np.empty_like(e)
    np.subtract(t[0], ne[1], out=out[0])
    np.add(t[1], ne[0], out=out[1])
    dd = d[0:2] * e[0:2]
    np.add(dd[0], dd[1], out=out[2])
    np.subtract(1.0, out[2], out=out[2])
    return out


def _inv_sym3(s):
    """Return (inverse, ok, count of ok, 0.5 (s + s^T)) of 3x3 matrices ``s`` (3, 3, M).

    The inverse of the symmetrised matrix is its cofactor matrix (row ``i`` is the cross product
    of rows ``i + 1`` and ``i + 2``) over the determinant. ``ok`` is False where the determinant
    is not positive and finite (the single filter's ``singular_innovation_covariance``); the
    inverse there is garbage.
    """
    s = s + s.transpose(1, 0, 2)
    s *= 0.5
    r = s[_R5]
    a = r[1:4][:, _R5]
    b = r[2:5][:, _R5]
    inv = a[:, 1:4] * b[:, 2:5]
    inv -= a[:, 2:5] * b[:, 1:4]
    det = _dot3(s[0], inv[0])
    ok = det > 0.0
    ok &= np.isfinite(det)
    n = np.count_nonzero(ok)
    inv /= det if n == len(ok) else np.where(ok, det, 1.0)
    return inv, ok, n, s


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
        self.M = m = len(settings_list)
        self._s = s0
        v = {name: np.array([float(getattr(s, name)) for s in settings_list])
             for name in VARYING_SETTINGS}
        self._v = v  # (M,) arrays
        c = {name: _uniform(a) for name, a in v.items()}
        self._c = c  # floats where all sets agree, else (M,) arrays
        up, north, east = (np.array(x) for x in _FRAME_AXES[s0.world_frame])
        self._up = up
        self._up_z = float(up[2])  # up is +-e_z in every frame
        self._g_z = c['gravity'] * self._up_z  # world gravity reaction along z
        d = s0.magnetic_declination
        self._mag_north = math.cos(d) * north + math.sin(d) * east
        # The world axes the magnetic reference can have a component along.
        self._m_axes = [k for k in range(3) if self._mag_north[k] != 0.0 or up[k] != 0.0]
        self._R_accel = c['accel_noise'] ** 2
        self._R_mag = c['mag_noise'] ** 2
        self._R_zero = c['zero_rate_noise'] ** 2
        self._qg = 0.25 * c['gyro_noise'] ** 2
        self._qbg = c['gyro_bias_noise'] ** 2
        self._qba = c['accel_bias_noise'] ** 2
        self._exact = s0.integrator == 'exact'
        self._mean_rate = s0.gyro_step_rate == 'mean'
        self._skew_block = s0.a_matrix_block == 'skew'
        self._continuous = s0.process_noise == 'continuous'
        self._lp_on = v['accel_lowpass_time_constant'] > 0.0
        self._lp_n = int(np.count_nonzero(self._lp_on))
        self._lp_tau = _uniform(np.where(self._lp_on, v['accel_lowpass_time_constant'], 1.0))
        self._gate_on = v['accel_nis_gate'] > 0.0
        self._gate_n = int(np.count_nonzero(self._gate_on))
        self._mag_gating = (v['mag_norm_tolerance'] > 0.0) | (v['mag_dip_tolerance'] > 0.0) | (
            (v['mag_reference_time_constant'] > 0.0) & s0.learn_magnetic_reference)
        self._mag_gating_n = int(np.count_nonzero(self._mag_gating))
        self._ntol_on = v['mag_norm_tolerance'] > 0.0
        self._ntol_n = int(np.count_nonzero(self._ntol_on))
        self._dtol_on = v['mag_dip_tolerance'] > 0.0
        self._dtol_n = int(np.count_nonzero(self._dtol_on))
        tau = v['mag_reference_time_constant']
        self._ref_learn = (tau > 0.0) & s0.learn_magnetic_reference
        self._ref_tau = _uniform(np.where(tau > 0.0, tau, 1.0))
        self._timeout_on = v['mag_disturbance_timeout'] > 0.0
        self._heading_sigma_differs = v['initial_heading_sigma'] != v['initial_attitude_sigma']
        # The rest detector's low-passes are the same in every set when its time constant is.
        self._rest_cols = 1 if isinstance(c['rest_filter_time_constant'], float) else m
        self._eye3 = np.eye(3)[:, :, None]
        self._F = np.zeros((3, 6, m))  # [F11 F12] work array
        self._T = np.empty((3, 9, m))  # attitude rows of F P
        self._q_dt = None  # the dt of the cached process noise
        self._q_diag = None
        self._q12 = None
        self.reset()

    # ---------------------------------------------------------------- state

    def reset(self):
        """Return every set to the uninitialised state."""
        m = self.M
        self.initialized = False
        self._q = np.zeros((4, m))
        self._q[3] = 1.0
        self._b = np.zeros((6, m))  # [b_g, b_a], one array (one addition per update)
        self._bg = self._b[0:3]
        self._ba = self._b[3:6]
        self._P = self._initial_covariance()
        self._p81 = self._P.reshape(81, m)  # a view: P is only changed in place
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
        self._q = np.ascontiguousarray(self._flip_sign(np.array(q, dtype=float)))
        c = _dcm(self._q)
        if not self._aligned[0]:
            self._set_heading_sigma(self._v['initial_heading_sigma'], self._heading_sigma_differs)
        self._lp_accel = np.repeat(a[:, None], self._rest_cols, axis=1)
        self._accel_world_lp = np.einsum('jim,j->im', c, a)
        self._last_accel_time = 0.0
        self.initialized = True

    def _set_heading_sigma(self, sigma, mask):
        """Give the heading error the std ``sigma`` (M,) in the sets of ``mask`` (M,)."""
        if not mask.any():
            return
        vv = _dcm_col2(self._q) * self._up_z  # C up: (3, M)
        outer = vv[:, None] * vv[None]
        proj = self._eye3 - outer
        p = self._P.copy()
        p[0:3, 3:9] = np.einsum('ikm,kjm->ijm', proj, p[0:3, 3:9])
        p[3:9, 0:3] = p[0:3, 3:9].transpose(1, 0, 2)
        p[0:3, 0:3] = np.einsum('ikm,klm,jlm->ijm', proj, p[0:3, 0:3], proj) + (
            0.25 * sigma * sigma) * outer
        np.copyto(self._P, p, where=mask)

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
        prev = self._gyro_prev
        bg = self._bg
        if self._exact:
            yb = 0.5 * (y + prev) if self._mean_rate and prev is not None else y
            w = yb[:, None] - bg
            ww = w * w
            rate2 = ww[0] + ww[1]
            rate2 += ww[2]
            rate = np.sqrt(rate2)
            self._q = self._exact_step(w, rate, dt)
        else:
            w = y[:, None] - bg
            w_prev = w if prev is None else prev[:, None] - bg
            self._q = self._flip_sign(self._suh3_step(self._q, w, w_prev, dt))
            ww = w * w
            rate2 = ww[0] + ww[1]
            rate2 += ww[2]
            rate = None
        self._gyro_prev = y
        self._time += dt
        if self._s.rest_detection:
            self._rest_gyro_window(y, dt)
        self._propagate_covariance(w, ww, rate2, rate, dt)

    def _rest_gyro_window(self, y, dt):
        c = self._c
        yc = y[:, None]
        if self._lp_gyro is None:
            self._lp_gyro = np.repeat(yc, self._rest_cols, axis=1)
        else:
            a = _exp(-dt / c['rest_filter_time_constant'])
            lp = self._lp_gyro
            lp *= a
            lp += (1.0 - a) * yc
        lp = self._lp_gyro
        thr2 = c['rest_gyro_threshold'] ** 2
        d = yc - lp
        self._rest_gyro_ok = (_dot3(lp, lp) < thr2) & (_dot3(d, d) < thr2)

    def _rotate(self, pv, p0=None):
        """Return ``normalise(q (x) [pv, p0])`` (4, M), sign-flipped, of the nominal ``q``.

        :param pv: vector parts (3, M); ``p0``: scalar parts (M,), None for 1.
        """
        q = self._q
        e = q[0:3]
        eta = q[3]
        out = np.empty((4, self.M))
        oe = out[0:3]
        np.multiply(pv, eta, out=oe)
        if p0 is None:
            oe += e
            np.subtract(eta, _dot3(e, pv), out=out[3])
        else:
            oe += e * p0
            np.multiply(eta, p0, out=out[3])
            out[3] -= _dot3(e, pv)
        oe += _cross(e, pv)
        sq = out * out
        n = sq[0] + sq[1]
        n += sq[2]
        n += sq[3]
        np.sqrt(n, out=n)
        out /= n
        if self._s.sign_flip:
            neg = out[3] < 0.0
            if np.count_nonzero(neg):
                np.negative(out, out=out, where=neg)
        return out

    def _exact_step(self, w, rate, dt):
        """Return ``normalise(q (x) exp_increment(w, dt))`` (4, M) for the rates ``w`` (3, M)."""
        m = self.M
        half = rate * (0.5 * dt)
        small = half < 1e-4
        n = np.count_nonzero(small)
        if n == 0:
            sinc = np.sin(half)
            sinc /= rate
        else:
            ser = half * half
            ser /= 6.0
            np.subtract(1.0, ser, out=ser)
            ser *= 0.5 * dt
            if n == m:
                sinc = ser
            else:
                sinc = np.where(small, ser, np.sin(half) / np.where(small, 1.0, rate))
        return self._rotate(w * sinc, np.cos(half))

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
        q = _qmul(q, p)
        return q / np.sqrt(np.einsum('im,im->m', q, q))

    def _f_coefficients(self, rate2, rate, dt):
        """Return ``[s1, c1, s2]`` (3, M) of ``F`` (series below ``_SMALL_ANGLE``)."""
        m = self.M
        theta2 = rate2 * dt
        theta2 *= dt
        small = theta2 < _SMALL_ANGLE ** 2
        n = np.count_nonzero(small)
        coef = None
        if n:
            coef = theta2 / _SER_D
            np.subtract(1.0, coef, out=coef)
            coef *= theta2 / _SER_C
            np.subtract(_SER_B, coef, out=coef)
            coef *= np.array([[dt], [dt * dt], [dt ** 3]])
            if n == m:
                return coef
        r2 = rate2 if n == 0 else np.where(small, 1.0, rate2)
        r = np.sqrt(r2) if rate is None or n else rate
        closed = np.empty((3, m))
        rt = r * dt
        s1 = np.sin(rt, out=closed[0])
        s1 /= r
        c1 = np.cos(rt, out=closed[1])
        np.subtract(1.0, c1, out=c1)
        c1 /= r2
        np.subtract(dt, s1, out=closed[2])
        closed[2] /= r2
        if coef is None:
            return closed
        return np.where(small, coef, closed)

    def _propagate_covariance(self, w, ww, rate2, rate, dt):
        p = self._P
        m = self.M
        if self._skew_block:
            coef = self._f_coefficients(rate2, rate, dt)
            wx = _skew(w)
            wx2 = w[:, None] * w[None]  # [w x]^2 = w w^T - |w|^2 I
            ww5 = ww[_R5]
            np.negative(ww5[1:4] + ww5[2:5], out=wx2.reshape(9, m)[0::4])
            f = self._F
            f4 = f.reshape(3, 2, 3, m)
            # F11 = I - s1 [w x] + c1 [w x]^2, F12 = -0.5 (dt I - c1 [w x] + s2 [w x]^2)
            np.multiply(wx2[:, None], coef[None, 1:3, None], out=f4)
            f4 -= wx[:, None] * coef[None, 0:2, None]
            f18 = f.reshape(18, m)
            f18[0:15:7] += 1.0
            f18[3:18:7] += dt
            f[:, 3:6] *= -0.5
            t = np.einsum('ikm,kjm->ijm', f, p[0:6], out=self._T)
            pqq = np.einsum('ikm,jkm->ijm', t[:, 0:6], f)
        else:
            h = -0.5 * dt
            t = p[0:3] + h * p[3:6]
            pqq = t[:, 0:3] + h * t[:, 3:6]
        p[0:3, 3:9] = t[:, 3:9]
        p[3:9, 0:3] = t[:, 3:9].transpose(1, 0, 2)
        p[0:3, 0:3] = pqq
        p81 = self._p81
        if dt != self._q_dt:
            if self._continuous:
                q11 = self._qg * dt + self._qbg * dt ** 3 / 12.0
                q22 = self._qbg * dt
                q33 = self._qba * dt
                self._q12 = -0.25 * self._qbg * dt * dt
            else:
                q11, q22, q33 = self._qg, self._qbg, self._qba
            diag = np.broadcast_arrays(q11, q22, q33)
            self._q_diag = np.repeat(np.array(diag, dtype=float).reshape(3, -1), 3, axis=0)
            self._q_dt = dt
        p81[0:81:10] += self._q_diag
        if self._continuous:
            p81[3:30:10] += self._q12
            p81[27:54:10] += self._q12

    # ------------------------------------------------------------------- updates

    def _correct(self, g, s, z, mask=None, gate=False):
        """Apply the optimal-gain update with ``G = (P H^T)^T`` (3, 9, M) and ``S`` (3, 3, M).

        ``P <- P - G^T S^-1 G`` (Joseph's form for the optimal gain), ``dx = G^T S^-1 z``, in the
        sets of ``mask`` (None: all) whose ``S`` is invertible (and, with ``gate``, whose NIS
        passes the accelerometer's gate).

        :param z: innovations (3, M).
        :returns: (nis (M,), ok (M,), accepted (M,)).
        """
        m = self.M
        s_inv, ok, n, s_sym = _inv_sym3(s)
        v = (s_inv * z[None]).sum(axis=1)  # S^-1 z
        nis = _dot3(z, v)
        accepted = ok
        if mask is not None:
            accepted = accepted & mask
            n = np.count_nonzero(accepted)
        if gate and self._gate_n:
            accepted = accepted & ~(self._gate_on & (nis > self._c['accel_nis_gate']))
            n = np.count_nonzero(accepted)
        if n:
            kt = np.einsum('jlm,lim->jim', s_inv, g)  # K^T (3, 9)
            dx = (g * v[:, None]).sum(axis=0)  # K z (9, M)
            tt = np.einsum('jlm,lim->jim', s_sym, kt)  # (K S - 2 P H^T)^T
            tt -= g
            tt -= g
            x = np.einsum('lim,ljm->ijm', tt, kt)  # as the single filter: sym(P + t K^T)
            x += self._P
            p = self._P if n == m else np.empty_like(self._P)
            np.add(x, x.transpose(1, 0, 2), out=p)
            p *= 0.5
            q = self._rotate(dx[0:3])
            if n == m:
                self._q = q
                self._b += dx[3:9]
            else:
                np.copyto(self._P, p, where=accepted)
                np.copyto(self._q, q, where=accepted)
                np.add(self._b, dx[3:9], out=self._b, where=accepted)
        return nis, ok, accepted

    def update_accel(self, accel):
        """Correct tilt and accelerometer bias with one sample in every set.

        :param accel: accelerometer reading in m/s^2, body axes, shape (3,), finite.
        :returns: (nis (M,), accepted (M,) bool).
        """
        m = self.M
        if not self.initialized:
            return np.full(m, np.nan), np.zeros(m, dtype=bool)
        y = np.asarray(accel, dtype=float).reshape(3)
        dt = self._time - self._last_accel_time
        self._last_accel_time = self._time
        if self._s.rest_detection:
            self._rest_accel_window(y, dt)
        yc = y[:, None]
        if self._lp_n:
            c = _dcm(self._q)
            a = _exp(-dt / self._lp_tau)
            cty = np.dot(y, c.reshape(3, 3 * m)).reshape(3, m)  # C^T y
            lp = self._accel_world_lp
            if self._lp_n < m:
                lp = lp.copy()
            lp *= a
            lp += (1.0 - a) * cty
            yl = c[:, 0] * lp[0]
            yl += c[:, 1] * lp[1]
            yl += c[:, 2] * lp[2]
            if self._lp_n == m:
                yc = yl
            else:
                np.copyto(self._accel_world_lp, lp, where=self._lp_on)
                yc = np.where(self._lp_on, yl, yc)
            c_g = c[:, 2] * self._g_z
        else:
            c_g = _dcm_col2(self._q)
            c_g *= self._g_z
        innovation = yc - (c_g + self._ba)
        hq = _skew(c_g + c_g)
        p = self._P
        g = np.einsum('jkm,kim->jim', hq, p[0:3])  # (P H^T)^T, H = [hq, 0, I]
        g += p[6:9]
        s_mat = np.einsum('jkm,lkm->jlm', hq, g[:, 0:3])
        s_mat += g[:, 6:9].transpose(1, 0, 2)  # H P H^T
        if self._s.adaptive_external_accel:
            r = np.zeros((3, 3, m))
            for i in range(3):
                r[i, i] = self._R_accel
            s_mat += self._adapt_external_accel(innovation, s_mat, r)
        else:
            s_mat.reshape(9, m)[0::4] += self._R_accel
        nis, ok, accepted = self._correct(g, s_mat, innovation, gate=True)
        return np.where(ok, nis, np.nan), accepted

    def _rest_accel_window(self, y, dt):
        c = self._c
        a = _exp(-dt / c['rest_filter_time_constant'])
        lp = self._lp_accel
        lp *= a
        lp += (1.0 - a) * y[:, None]
        d = y[:, None] - lp
        still = self._rest_gyro_ok & (_dot3(d, d) < c['rest_accel_threshold'] ** 2)
        self._rest_time = np.where(still, self._rest_time + dt, 0.0)
        self._at_rest = (self._rest_time > 0.0) & (self._rest_time >= c['rest_min_duration'])
        if self._lp_gyro is not None and np.count_nonzero(self._at_rest):
            m = self.M
            g = self._P[3:6].copy()  # (P H^T)^T, H = [0, I, 0]
            s_mat = g[:, 3:6].copy()
            s_mat.reshape(9, m)[0::4] += self._R_zero
            mask = None if np.count_nonzero(self._at_rest) == m else self._at_rest
            self._correct(g, s_mat, self._lp_gyro - self._bg, mask=mask)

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
        c = _dcm(self._q)
        r3 = c[:, 2] * self._up_z
        accepted = none.copy()
        todo = self._aligned.copy()
        if np.count_nonzero(self._aligned) < m:
            yc = np.repeat(y[:, None], m, axis=1)
            na = ~self._aligned
            q_t, ok = self._triad(r3, yc)
            ok &= na
            q_t = np.where(np.einsum('im,im->m', q_t, self._q) < 0.0, -q_t, q_t)
            self._q = np.ascontiguousarray(np.where(ok, self._flip_sign(q_t), self._q))
            self._aligned |= ok
            self._set_heading_sigma(self._v['initial_attitude_sigma'],
                                    ok & self._heading_sigma_differs)
            learn = ok & ~self._ref_known
            if learn.any():
                self._learn_mag_reference(r3, yc, learn)
            self._ref_samples = np.where(ok, 1.0, self._ref_samples)
            accepted |= ok
        yn = math.sqrt(float(y @ y))
        if np.count_nonzero(self._ref_known) < m:
            unknown = todo & ~self._ref_known
            if unknown.any():
                if yn == 0.0:
                    todo &= ~unknown
                else:
                    self._learn_mag_reference(r3, np.repeat(y[:, None], m, axis=1), unknown)
        skip = none
        if self._mag_gating_n and yn != 0.0:
            gating = todo & self._mag_gating
            if np.count_nonzero(gating):
                skip = self._mag_disturbance(y, yn, r3, gating)
                todo &= ~skip
        n = np.count_nonzero(todo)
        if n:
            accepted |= self._mag_correct(y, c, r3, todo, n)
        return accepted, skip

    def _mag_disturbance(self, y, yn, r3, gating):
        """Return the sets (M,) whose sample is skipped as disturbed (as ``AttitudeEKF``)."""
        c = self._c
        m = self.M
        t = self._time
        dip = np.dot(y, r3)
        np.negative(dip, out=dip)
        dip /= yn
        np.clip(dip, -1.0, 1.0, out=dip)
        np.arcsin(dip, out=dip)
        strength = self._strength
        disturbed = np.zeros(m, dtype=bool)
        if self._ntol_n:
            x = np.abs(yn - strength) > c['mag_norm_tolerance'] * strength
            disturbed |= x if self._ntol_n == m else x & self._ntol_on
        if self._dtol_n:
            x = np.abs(dip - self._dip) > c['mag_dip_tolerance']
            disturbed |= x if self._dtol_n == m else x & self._dtol_on
        quiet = gating & ~disturbed
        learn = quiet & self._ref_learn
        n_learn = np.count_nonzero(learn)
        if n_learn:
            n = self._ref_samples
            n += learn
            dt = np.fmax(t - self._last_mag_time, 0.0)  # 0 before the first sample (NaN)
            dt /= self._ref_tau
            a = np.exp(-dt)
            np.subtract(1.0, a, out=a)
            np.maximum(1.0 / n, a, out=a)
            ds = yn - strength
            ds *= a
            dd = dip - self._dip
            dd *= a
            if n_learn == m:
                strength += ds
                self._dip += dd
            else:
                np.add(strength, ds, out=strength, where=learn)
                np.add(self._dip, dd, out=self._dip, where=learn)
        bad = gating & disturbed
        n_bad = np.count_nonzero(bad)
        if n_bad == 0:
            # Fast path: nothing disturbed, every gated set is quiet.
            if n_learn:
                self._update_mag_reference()
            if np.count_nonzero(gating) == m:
                self._disturbed_since.fill(np.nan)
                self._last_mag_time.fill(t)
            else:
                self._disturbed_since[gating] = np.nan
                self._last_mag_time[gating] = t
            return np.zeros(m, dtype=bool)
        since = np.where(bad & np.isnan(self._disturbed_since), t, self._disturbed_since)
        renew = bad & self._timeout_on & (t - since >= c['mag_disturbance_timeout'])
        self._strength = np.where(renew, yn, self._strength)
        self._dip = np.where(renew, dip, self._dip)
        if n_learn or renew.any():
            self._update_mag_reference()
        self._ref_samples = np.where(renew, 1.0, self._ref_samples)
        self._disturbed_since = np.where(quiet | renew, np.nan, since)
        skip = bad & ~renew
        self._last_mag_time = np.where(quiet | skip, t, self._last_mag_time)
        return skip

    def _mag_correct(self, y, c, r3, mask, n):
        """Apply the heading-only update in the ``n`` sets of ``mask``; return the applied sets.

        :param c: ``C(q)`` (3, 3, M); ``r3``: the world vertical in body axes (3, M).
        """
        m = self.M
        mw = self._m_world
        k0 = self._m_axes[0]
        c_m = c[:, k0] * mw[k0]
        for k in self._m_axes[1:]:
            c_m += c[:, k] * mw[k]
        hq = _skew(c_m + c_m)
        p = self._P
        g = np.einsum('jkm,kim->jim', hq, p[0:3])  # (P H^T)^T, H = [hq, 0, 0]
        s_mat = np.einsum('jkm,lkm->jlm', hq, g[:, 0:3])
        s_mat.reshape(9, m)[0::4] += self._R_mag
        s_inv, ok, n_ok, s_mat = _inv_sym3(s_mat)
        if n_ok < m:
            mask = mask & ok
            n = np.count_nonzero(mask)
            if not n:
                return mask
        innovation = y[:, None] - c_m
        # K_q = r3 k^T with k = S^-1 (P H^T)[0:3]^T r3; the bias rows of K are zero.
        k = (s_inv * (g[:, 0:3] * r3[None]).sum(axis=1)[None]).sum(axis=1)
        vv = (g * k[:, None]).sum(axis=0)  # (P H^T) k (9, M)
        sk = _dot3(k, (s_mat * k[None]).sum(axis=1))  # k^T S k
        pn = p if n == m else p.copy()
        o = r3[:, None] * vv[None]  # r3 vv^T (3, 9)
        pn[0:3] -= o
        pn[0:3, 0:3] -= o[:, 0:3].transpose(1, 0, 2)
        rr = r3[:, None] * r3[None]
        rr *= sk
        pn[0:3, 0:3] += rr
        pn[3:9, 0:3] = pn[0:3, 3:9].transpose(1, 0, 2)
        p81 = pn.reshape(81, m)
        p81[_QQ_LOW] = p81[_QQ_UP]
        q = self._rotate(r3 * _dot3(k, innovation))
        if n == m:
            self._q = q
        else:
            np.copyto(p, pn, where=mask)
            np.copyto(self._q, q, where=mask)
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
