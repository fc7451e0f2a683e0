"""Many ``AttitudeEKF`` filters with different settings run at once on the same inputs (numpy).

``BatchedEKF(settings_list)`` holds ``M`` filters that see the same measurements and differ only
in their numeric settings (noises, initial sigmas, the robustness features' thresholds and time
constants, gravity, magnetic reference). It reproduces ``AttitudeEKF`` set by set (same
equations, same branches; the test checks the estimates to 1e-12): every per-set branch (NIS
gate, rest detected, magnetic disturbance, singular innovation covariance, heading alignment,
small-angle series) is a mask over the sets, never a loop over them. When every set takes the
same branch (the common case) the step runs unmasked and in place; otherwise the sets are
merged with the mask. Switches and frames (the bool and string settings and
``magnetic_declination``) must be equal across the sets. A numeric setting with one value in
all sets is held as a Python float: e.g. the rest detector, whose low-passes and state then are
one for all sets (computed as the single filter computes them), or a fixed magnetic reference,
which is folded into the constant maps below.

Layout: the set axis is last and contiguous: ``q`` (4, M), biases (6, M), ``P`` (9, 9, M).
The cost of a step is mostly the number of numpy calls (about 1 us each) plus, for many sets,
the products with ``P``, so the step is written with few calls:

* quaternion algebra as constant maps (one BLAS call) of the outer product of the operands:
  ``q (x) p = Q vec(q p^T)``, ``vec(C(q)) = D [vec(q q^T); 1]`` (``C(q) g`` and a fixed
  magnetic model ``C(q) m`` folded in when gravity and the reference are equal in all sets),
  skew matrices as maps of their vectors;
* products with ``P`` as ``einsum`` over the set axis; predict: only the attitude rows of ``F``
  differ from the identity, so the attitude rows of ``F P`` are ``T = [F11 F12] P[0:6]`` and the
  attitude block of ``F P F^T`` is ``T[:, 0:6] [F11 F12]^T``; ``Q`` is added on its diagonals;
* the accelerometer and zero-rate updates form ``sym(P + (K S - 2 P H^T) K^T)`` as the single
  filter does: Joseph's form expanded, whose first-order error in ``K`` is antisymmetric and
  cancels in ``sym``. ``P - P H^T S^-1 H P``, equal in exact arithmetic, keeps ``K``'s rounding
  error times ``cond(S)`` (thousands along gravity, where only the accelerometer bias and
  noise enter ``S``) and drifted from the single filter by 2e-11 in ``q`` on the tests;
* the magnetometer's projected gain ``K_q = r3 k^T`` (bias rows zero) makes its update
  ``P - r3 v^T - v r3^T + (k^T S k) r3 r3^T`` with ``v = P H^T k``: attitude rows and columns;
* 3x3 inverses by cofactors (the 12 products of the six entries gathered at once).

``run_arrays(arrays, settings_list)`` drives the filters the way ``EstimatorCore`` does (first
valid IMU message initialises, then per IMU message ``predict`` + ``update_accel``, per
magnetometer message ``update_mag``); ``load_arrays(bag)`` reads a bag in the replay's order.
"""

from dataclasses import dataclass, fields
import math

import numpy as np

from estimator import quaternion as quat
from estimator.ekf import _dcm as _dcm_single, _EXTERNAL_ACCEL_WINDOW, _FRAME_AXES, \
    _MIN_HORIZONTAL_FRACTION, _qmul, _SMALL_ANGLE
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
# The rest detector's settings: when all are equal in all sets, so is the detector's state.
REST_SETTINGS = ('rest_filter_time_constant', 'rest_gyro_threshold', 'rest_accel_threshold',
                 'rest_min_duration')


def _bilinear_map(f, n_a, n_b):
    """Return ``K`` with ``f(a, b) = K @ vec(a b^T)`` for a bilinear ``f`` of vectors."""
    ea, eb = np.eye(n_a), np.eye(n_b)
    return np.column_stack([np.asarray(f(ea[i], eb[j]), dtype=float).reshape(-1)
                            for i in range(n_a) for j in range(n_b)])


def _dcm_map():
    """Return ``D`` (9, 17) with ``vec(C(q)) = D @ [vec(q q^T); 1]`` (``ekf._dcm``'s terms)."""
    e = np.eye(4)
    c0 = _dcm_single(np.zeros(4)).reshape(9)
    k = np.zeros((9, 16))
    for a in range(4):
        k[:, 5 * a] = _dcm_single(e[a]).reshape(9) - c0
    for a in range(4):
        for b in range(a + 1, 4):
            x = _dcm_single(e[a] + e[b]).reshape(9) - c0 - k[:, 5 * a] - k[:, 5 * b]
            k[:, 4 * a + b] = k[:, 4 * b + a] = 0.5 * x
    return np.column_stack([k, c0])


def _skew_map(scale):
    """Return ``K`` (9, 3) with ``vec(scale [p x]) = K @ p``."""
    k = np.zeros((9, 3))
    for i, j, c, sign in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1),
                          (2, 0, 1, -1), (2, 1, 0, 1)):
        k[3 * i + j, c] = sign * scale
    return k


_QMUL = _bilinear_map(_qmul, 4, 4)  # q (x) p = _QMUL @ vec(q p^T)
_DCM = _dcm_map()
_DCM_COL2 = _DCM[[2, 5, 8]]  # C(q) e_z
_SKEW1 = _skew_map(1.0)
_SKEW2 = _skew_map(2.0)
# [w x]^2 = w w^T - |w|^2 I as a map of vec(w w^T); the diagonal -(w_j^2 + w_k^2) as the single
# filter forms it (without cancellation).
_W2 = np.eye(9)
for _i in range(3):
    _W2[4 * _i, 4 * _i] = 0.0
    for _j in range(3):
        if _j != _i:
            _W2[4 * _i, 4 * _j] = -1.0
# [vec([w x]^2); vec([w x])] = _WMAP @ [vec(w w^T); w]
_WMAP = np.zeros((18, 12))
_WMAP[0:9, 0:9] = _W2
_WMAP[9:18, 9:12] = _SKEW1
_ONES3 = np.ones((1, 3))
_ONES4 = np.ones((1, 4))
# 0.5 (S + S^T) as its six entries a b c d e f and as vec(0.5 (S + S^T)), of vec(S).
_SYM15 = np.zeros((15, 9))
for _k, (_u, _l) in enumerate(zip((0, 1, 2, 4, 5, 8, 0, 1, 2, 3, 4, 5, 6, 7, 8),
                                  (0, 3, 6, 4, 7, 8, 0, 3, 6, 1, 4, 7, 2, 5, 8))):
    _SYM15[_k, _u] += 0.5
    _SYM15[_k, _l] += 0.5
# The process noise's items in the flattened P: the diagonal, then the gyro cross terms.
_Q_ITEMS = np.array([0, 10, 20, 30, 40, 50, 60, 70, 80, 3, 13, 23, 27, 37, 47])
# Rows i, i + 1, i + 2 (mod 3) of a 3-vector are the slices [0:3], [1:4], [2:5] of x[_R5].
_R5 = np.array([0, 1, 2, 0, 1])
# 3x3 symmetric inverse by cofactors: the products of each cofactor's two terms of the six
# entries, the full inverse of the six cofactors.
_COF_IJ = np.array([3, 2, 1, 0, 1, 0, 4, 1, 2, 2, 0, 1, 5, 4, 4, 5, 2, 3, 4, 5, 3, 2, 4, 1])
_S9 = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])
# The magnetometer update mirrors the attitude block's lower triangle from its upper one.
_QQ_UP = np.array([1, 2, 11])
_QQ_LOW = np.array([9, 18, 19])


def _uniform(a):
    """Return ``a`` (M,) as a float when all its items are equal, else ``a``."""
    return float(a[0]) if np.all(a == a[0]) else a


def _exp(x):
    """Return ``exp(x)`` of a float (math) or an array (numpy)."""
    return math.exp(x) if isinstance(x, float) else np.exp(x)


def _dot3(a, b):
    """Return ``a . b`` along the first axis (length 3): ``a0 b0 + a1 b1 + a2 b2``."""
    p = a * b
    out = p[0] + p[1]
    out += p[2]
    return out


def _inv_sym3(s):
    """Return (inverse, ok (M,), count of ok, symmetrised) of ``0.5 (s + s^T)``.

    ``s``, the inverse and the symmetrised matrix are (3, 3, M); the inverse is by cofactors
    (the single filter's formulas); ``ok`` is False where the determinant is not positive and
    finite (the single filter's ``singular_innovation_covariance``), the inverse there is
    garbage.
    """
    xs = np.dot(_SYM15, s.reshape(9, -1))
    x = xs[0:6]  # a b c d e f of [[a, b, c], [b, d, e], [c, e, f]]
    f = x[_COF_IJ]
    pr = f[0:12] * f[12:24]
    cof = pr[0:6] - pr[6:12]  # c00 c01 c02 c11 c12 c22
    det = np.dot(_ONES3, x[0:3] * cof[0:3])[0]
    ok = det > 0.0
    ok &= np.isfinite(det)
    n = np.count_nonzero(ok)
    inv = cof[_S9]
    inv /= det if n == len(det) else np.where(ok, det, 1.0)
    return inv.reshape(3, 3, -1), ok, n, xs[6:15].reshape(3, 3, -1)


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
        self._rest_shared = all(isinstance(c[n], float) for n in REST_SETTINGS)
        self._eye3 = np.eye(3)[:, :, None]
        # Constant maps of [vec(q q^T); 1] (17, M): the accelerometer's model C(q) g (after
        # C(q) itself with the low-pass); the magnetometer's C(q) m and the world vertical
        # C(q) up when the reference is fixed and equal in all sets, else C(q) and C(q) up.
        gz = self._g_z if isinstance(self._g_z, float) else 1.0
        acc = gz * _DCM_COL2
        self._A_acc = np.vstack([_DCM, acc]) if self._lp_n else acc
        r3 = self._up_z * _DCM_COL2
        mag_fixed = not s0.learn_magnetic_reference and all(
            isinstance(c[n], float) for n in ('magnetic_field_strength', 'magnetic_dip'))
        self._A_mag_general = np.vstack([_DCM, r3])
        self._A_mag_fixed = None
        if mag_fixed:
            mw = c['magnetic_field_strength'] * (math.cos(c['magnetic_dip']) * self._mag_north
                                                 - math.sin(c['magnetic_dip']) * up)
            cm = np.einsum('ikc,k->ic', _DCM.reshape(3, 3, 17), mw)
            self._A_mag_fixed = np.vstack([cm, r3])
        self._qq = np.ones((17, m))  # [vec(q q^T); 1]
        self._qq44 = self._qq[0:16].reshape(4, 4, m)
        self._qp = np.empty((16, m))  # vec(q p^T)
        self._qp44 = self._qp.reshape(4, 4, m)
        self._p4 = np.ones((4, m))  # a quaternion factor [p; p0] (p0 = 1 for the resets)
        self._p4_row = self._p4[None]
        self._wv = np.empty((12, m))  # [vec(w w^T); w]
        self._wv33 = self._wv[0:9].reshape(3, 3, m)
        self._F = np.empty((3, 6, m))  # [F11 F12]
        self._F4 = self._F.reshape(3, 2, 3, m)
        self._F18 = self._F.reshape(18, m)
        # Work arrays of the updates (allocating arrays of P's size every step costs page
        # faults once they are above the allocator's mmap threshold).
        self._hz = np.empty((10, 3, m))  # [P H^T; z^T] of the accelerometer / zero-rate update
        self._kv = np.empty((10, 3, m))  # [K; (S^-1 z)^T]
        self._kt = np.empty((9, 3, m))  # K S - 2 P H^T
        self._x = np.empty((9, 9, m))  # P + (K S - 2 P H^T) K^T
        self._hm = np.empty((11, 3, m))  # [P H^T; a^T; z^T] of the magnetometer update
        self._o = np.empty((3, 9, m))  # r3 (P H^T k)^T
        self._ones = np.ones(m, dtype=bool)
        self._T = np.empty((3, 9, m))  # attitude rows of F P
        self._T_r = self._T[:, 3:9]
        self._T_rT = self._T_r.transpose(1, 0, 2)
        eye = np.eye(3)[:, :, None]
        self._R_accel_mat = eye * self._R_accel
        self._R_mag_mat = eye * self._R_mag
        self._R_zero_mat = eye * self._R_zero
        self._dt = None  # the step the cached constants below are for
        self._q_items = None
        self._q12 = None
        self._f0 = None
        self._ser = None
        self.reset()

    # ---------------------------------------------------------------- state

    def reset(self):
        """Return every set to the uninitialised state."""
        m = self.M
        self.initialized = False
        self._q = np.zeros((4, m))  # changed in place only
        self._q[3] = 1.0
        self._q_col = self._q[:, None]
        self._q_row = self._q[None]
        self._b = np.zeros((6, m))  # [b_g, b_a], one array (one addition per update)
        self._bg = self._b[0:3]
        self._ba = self._b[3:6]
        self._P = p = self._initial_covariance()
        self._p81 = p.reshape(81, m)  # views: P is only changed in place
        self._P_rows_q = p[0:3]
        self._P_rows_qg = p[0:6]
        self._P_cols_q = p[:, 0:3]
        self._P_cols_g = p[:, 3:6]
        self._P_cols_a = p[:, 6:9]
        self._P_qq = p[0:3, 0:3]
        self._P_qr = p[0:3, 3:9]
        self._P_rq = p[3:9, 0:3]
        self._P_T = p.transpose(1, 0, 2)
        self._gyro_prev = None
        self._aligned = np.zeros(m, dtype=bool)
        self._all_aligned = False
        self._time = 0.0
        self._last_accel_time = None
        self._lp_gyro = None
        self._lp_accel = None
        if self._rest_shared:
            self._rest_gyro_ok = False
            self._rest_time = 0.0
            self._rest = False
        else:
            self._rest_gyro_ok = np.zeros(m, dtype=bool)
            self._rest_time = np.zeros(m)
            self._rest = np.zeros(m, dtype=bool)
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
        self._all_known = not self._s.learn_magnetic_reference
        self._update_mag_reference()
        # A fixed reference is folded into the magnetometer's map until a renewal changes it.
        self._mag_fixed = self._A_mag_fixed is not None
        self._A_mag = self._A_mag_fixed if self._mag_fixed else self._A_mag_general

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

    def _dcm_col2(self):
        """Return ``C(q) e_z`` (3, M) of the nominal attitudes."""
        np.multiply(self._q_col, self._q_row, out=self._qq44)
        return np.dot(_DCM_COL2, self._qq)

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
        return np.broadcast_to(self._rest, (self.M,)).copy()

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
                self._all_aligned = True
                if self._s.learn_magnetic_reference:
                    self._learn_mag_reference(r3m, mm, np.ones(m, dtype=bool))
        if q is None:
            z_b = r3 * self._up[2]
            roll = math.atan2(z_b[1], z_b[2])
            pitch = math.asin(min(1.0, max(-1.0, -z_b[0])))
            q = np.repeat(np.asarray(quat.from_euler(roll, pitch, 0.0), dtype=float)[:, None],
                          m, axis=1)
        self._q[...] = self._flip_sign(np.array(q, dtype=float))
        if not self._aligned[0]:
            self._set_heading_sigma(self._v['initial_heading_sigma'], self._heading_sigma_differs)
        self._lp_accel = a.copy() if self._rest_shared else np.repeat(a[:, None], m, axis=1)
        self._accel_world_lp = np.einsum('jim,j->im', self._dcm(), a)
        self._last_accel_time = 0.0
        self.initialized = True

    def _dcm(self):
        """Return ``C(q)`` (3, 3, M) of the nominal attitudes."""
        np.multiply(self._q_col, self._q_row, out=self._qq44)
        return np.dot(_DCM, self._qq).reshape(3, 3, self.M)

    def _set_heading_sigma(self, sigma, mask):
        """Give the heading error the std ``sigma`` (M,) in the sets of ``mask`` (M,)."""
        if not mask.any():
            return
        vv = self._dcm_col2() * self._up_z  # C up: (3, M)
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
        self._all_known = bool(self._ref_known.all())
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
        if dt != self._dt:
            self._step_constants(dt)
        prev = self._gyro_prev
        if self._exact:
            yb = 0.5 * (y + prev) if self._mean_rate and prev is not None else y
            w = yb[:, None] - self._bg
            rate2 = np.dot(_ONES3, w * w)[0]
            rate = np.sqrt(rate2)
            self._exact_step(w, rate, dt)
        else:
            w = y[:, None] - self._bg
            w_prev = w if prev is None else prev[:, None] - self._bg
            self._q[...] = self._flip_sign(self._suh3_step(self._q, w, w_prev, dt))
            rate2 = np.dot(_ONES3, w * w)[0]
            rate = None
        self._gyro_prev = y
        self._time += dt
        if self._s.rest_detection:
            if self._rest_shared:
                self._rest_gyro_window_shared(y, dt)
            else:
                self._rest_gyro_window(y, dt)
        self._propagate_covariance(w, rate2, rate, dt)

    def _step_constants(self, dt):
        """Cache the constants of a step ``dt``: process noise, ``F``'s series and offsets."""
        if self._continuous:
            q11 = self._qg * dt + self._qbg * dt ** 3 / 12.0
            q22 = self._qbg * dt
            q33 = self._qba * dt
            self._q12 = -0.25 * self._qbg * dt * dt
        else:
            q11, q22, q33 = self._qg, self._qbg, self._qba
        q12 = self._q12 if self._continuous else 0.0
        items = np.broadcast_arrays(*([q11] * 3 + [q22] * 3 + [q33] * 3 + [q12] * 6))
        self._q_items = np.array(items, dtype=float).reshape(15, -1)
        # F's coefficients [c1, -s2 / 2, -s1, c1 / 2] below the small angle: the single
        # filter's series s1 = dt (1 - t / 6 (1 - t / 20)),
        # c1 = dt^2 (1 / 2 - t / 24 (1 - t / 30)), s2 = dt^3 (1 / 6 - t / 120 (1 - t / 42)) of
        # t = |w|^2 dt^2, as k0 + t (k1 + t k2).
        d1, d2, d3 = dt, dt * dt, dt ** 3
        s1 = (d1, -d1 / 6.0, d1 / 120.0)
        c1 = (0.5 * d2, -d2 / 24.0, d2 / 720.0)
        s2 = (d3 / 6.0, -d3 / 120.0, d3 / 5040.0)
        rows = np.array([c1, [-0.5 * x for x in s2], [-x for x in s1], [0.5 * x for x in c1]])
        self._ser = [rows[:, k:k + 1].copy() for k in range(3)]
        f0 = np.zeros((3, 6))
        f0[:, 0:3] = np.eye(3)
        f0[:, 3:6] = -0.5 * dt * np.eye(3)
        self._f0 = f0.reshape(18, 1)
        self._dt2 = dt * dt
        self._dt = dt

    def _rest_gyro_window_shared(self, y, dt):
        """Update the rest detector's gyro half, one for all sets (as ``AttitudeEKF``)."""
        c = self._c
        lp = self._lp_gyro
        if lp is None:
            lp = self._lp_gyro = y.copy()
        else:
            a = math.exp(-dt / c['rest_filter_time_constant'])
            lp *= a
            lp += (1.0 - a) * y
        thr2 = c['rest_gyro_threshold'] ** 2
        d = y - lp
        self._rest_gyro_ok = float(lp @ lp) < thr2 and float(d @ d) < thr2

    def _rest_gyro_window(self, y, dt):
        c = self._c
        yc = y[:, None]
        if self._lp_gyro is None:
            self._lp_gyro = np.repeat(yc, self.M, axis=1)
        else:
            a = np.exp(-dt / c['rest_filter_time_constant'])
            lp = self._lp_gyro
            lp *= a
            lp += (1.0 - a) * yc
        lp = self._lp_gyro
        thr2 = c['rest_gyro_threshold'] ** 2
        d = yc - lp
        self._rest_gyro_ok = (_dot3(lp, lp) < thr2) & (_dot3(d, d) < thr2)

    def _rotate(self, out):
        """Write ``normalise(q (x) p)`` (sign-flipped) of ``p = self._p4`` (4, M) to ``out``."""
        np.multiply(self._q_col, self._p4_row, out=self._qp44)
        q = np.dot(_QMUL, self._qp, out=out)
        n = np.dot(_ONES4, q * q)
        np.sqrt(n, out=n)
        q /= n
        if self._s.sign_flip:
            neg = q[3] < 0.0
            if np.count_nonzero(neg):
                np.negative(q, out=q, where=neg)
        return q

    def _exact_step(self, w, rate, dt):
        """Set ``q <- normalise(q (x) exp_increment(w, dt))`` for the rates ``w`` (3, M)."""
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
        p = self._p4
        np.multiply(w, sinc, out=p[0:3])
        np.cos(half, out=p[3])
        self._rotate(self._q)
        p[3] = 1.0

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
        """Return ``[c1, -s2 / 2, -s1, c1 / 2]`` (4, M) of ``F`` (series below the small angle)."""
        theta2 = rate2 * self._dt2
        small = theta2 < _SMALL_ANGLE ** 2
        n = np.count_nonzero(small)
        coef = None
        if n:
            k0, k1, k2 = self._ser
            coef = theta2 * k2
            coef += k1
            coef *= theta2
            coef += k0
            if n == self.M:
                return coef
        r2 = rate2 if n == 0 else np.where(small, 1.0, rate2)
        r = np.sqrt(r2) if rate is None or n else rate
        rt = r * dt
        s1 = np.sin(rt)
        s1 /= r
        c1 = np.cos(rt)
        np.subtract(1.0, c1, out=c1)
        c1 /= r2
        s2 = dt - s1
        s2 /= r2
        closed = np.array([c1, s2, s1, c1])
        closed *= np.array([[1.0], [-0.5], [-1.0], [0.5]])
        if coef is None:
            return closed
        return np.where(small, coef, closed)

    def _propagate_covariance(self, w, rate2, rate, dt):
        m = self.M
        p = self._P
        if self._skew_block:
            coef = self._f_coefficients(rate2, rate, dt)
            np.multiply(w[:, None], w[None], out=self._wv33)
            self._wv[9:12] = w
            wx = np.dot(_WMAP, self._wv).reshape(2, 3, 3, m)  # [w x]^2, [w x]
            # F11 = I + c1 [w x]^2 - s1 [w x], F12 = -dt / 2 I - s2 / 2 [w x]^2 + c1 / 2 [w x]
            f = self._F
            np.einsum('bijm,bkm->ikjm', wx, coef.reshape(2, 2, m), out=self._F4)
            self._F18 += self._f0
            t = np.einsum('ikm,kjm->ijm', f, self._P_rows_qg, out=self._T)
            pqq = np.einsum('ikm,jkm->ijm', t[:, 0:6], f)
            self._P_qr[...] = self._T_r
            self._P_rq[...] = self._T_rT
        else:
            h = -0.5 * dt
            t = p[0:3] + h * p[3:6]
            pqq = t[:, 0:3] + h * t[:, 3:6]
            self._P_qr[...] = t[:, 3:9]
            self._P_rq[...] = t[:, 3:9].transpose(1, 0, 2)
        self._P_qq[...] = pqq
        self._p81[_Q_ITEMS] += self._q_items

    # ------------------------------------------------------------------- updates

    def _correct(self, s, mask=None, gate=False):
        """Apply the optimal-gain update with ``[P H^T; z^T] = self._hz`` and ``S`` (3, 3, M).

        As ``AttitudeEKF._correct``: ``K = P H^T S^-1``, ``P <- sym(P + (K S - 2 P H^T) K^T)``,
        ``dx = K z``, in the sets of ``mask`` (None: all) whose ``S`` is invertible (and, with
        ``gate``, whose NIS passes the accelerometer's gate). ``P H^T`` is (9, 3, M), the
        innovations ``z`` (3, M).

        :returns: (nis (M,), ok (M,), accepted (M,)).
        """
        m = self.M
        hz = self._hz
        pht = hz[0:9]
        s_inv, ok, n, s_sym = _inv_sym3(s)
        kv = np.einsum('ilm,ljm->ijm', hz, s_inv, out=self._kv)  # [K; (S^-1 z)^T]
        dn = np.einsum('ijm,jm->im', kv, hz[9])  # [K z; z^T S^-1 z]
        nis = dn[9]
        accepted = ok
        if mask is not None:
            accepted = accepted & mask
            n = np.count_nonzero(accepted)
        if gate and self._gate_n:
            accepted = accepted & ~(self._gate_on & (nis > self._c['accel_nis_gate']))
            n = np.count_nonzero(accepted)
        if n:
            k = kv[0:9]
            p = self._p4
            dx = dn[0:9]
            t = np.einsum('ilm,ljm->ijm', k, s_sym, out=self._kt)  # K S
            t -= pht
            t -= pht
            x = np.einsum('ilm,jlm->ijm', t, k, out=self._x)  # t K^T
            x += self._P
            pn = self._P if n == m else np.empty_like(x)
            np.add(x, x.transpose(1, 0, 2), out=pn)
            pn *= 0.5
            p[0:3] = dx[0:3]
            if n == m:
                self._rotate(self._q)
                self._b += dx[3:9]
            else:
                np.copyto(self._P, pn, where=accepted)
                np.copyto(self._q, self._rotate(np.empty((4, m))), where=accepted)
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
            if self._rest_shared:
                self._rest_accel_window_shared(y, dt)
            else:
                self._rest_accel_window(y, dt)
        np.multiply(self._q_col, self._q_row, out=self._qq44)
        cc = np.dot(self._A_acc, self._qq)
        yc = y[:, None]
        if self._lp_n:
            c = cc[0:9].reshape(3, 3, m)
            c_g = cc[9:12]
            a = _exp(-dt / self._lp_tau)
            cty = np.dot(y, cc[0:9].reshape(3, 3 * m)).reshape(3, m)  # C^T y
            lp = self._accel_world_lp
            if self._lp_n < m:
                lp = lp.copy()
            lp *= a
            lp += (1.0 - a) * cty
            yl = np.einsum('ijm,jm->im', c, lp)
            if self._lp_n == m:
                yc = yl
            else:
                np.copyto(self._accel_world_lp, lp, where=self._lp_on)
                yc = np.where(self._lp_on, yl, yc)
        else:
            c_g = cc
        if not isinstance(self._g_z, float):
            c_g = c_g * self._g_z
        innovation = np.subtract(yc, c_g + self._ba, out=self._hz[9])
        hq = np.dot(_SKEW2, c_g).reshape(3, 3, m)
        pht = self._hz[0:9]
        np.einsum('ikm,jkm->ijm', self._P_cols_q, hq, out=pht)  # P H^T, H = [hq, 0, I]
        pht += self._P_cols_a
        s_mat = np.einsum('jkm,klm->jlm', hq, pht[0:3])
        s_mat += pht[6:9]  # H P H^T
        if self._s.adaptive_external_accel:
            r = np.zeros((3, 3, m))
            for i in range(3):
                r[i, i] = self._R_accel
            s_mat += self._adapt_external_accel(innovation, s_mat, r)
        else:
            s_mat += self._R_accel_mat
        nis, ok, accepted = self._correct(s_mat, gate=True)
        if np.count_nonzero(ok) < m:
            nis = np.where(ok, nis, np.nan)
        return nis, accepted

    def _rest_accel_window_shared(self, y, dt):
        """Update the rest detector's accelerometer half (one for all sets), zero-rate update."""
        c = self._c
        lp = self._lp_accel
        a = math.exp(-dt / c['rest_filter_time_constant'])
        lp *= a
        lp += (1.0 - a) * y
        d = y - lp
        if self._rest_gyro_ok and float(d @ d) < c['rest_accel_threshold'] ** 2:
            self._rest_time += dt
        else:
            self._rest_time = 0.0
        self._rest = self._rest_time > 0.0 and self._rest_time >= c['rest_min_duration']
        if self._rest and self._lp_gyro is not None:
            self._zero_rate_update(self._lp_gyro[:, None] - self._bg, None)

    def _rest_accel_window(self, y, dt):
        c = self._c
        a = np.exp(-dt / c['rest_filter_time_constant'])
        lp = self._lp_accel
        lp *= a
        lp += (1.0 - a) * y[:, None]
        d = y[:, None] - lp
        still = self._rest_gyro_ok & (_dot3(d, d) < c['rest_accel_threshold'] ** 2)
        self._rest_time = np.where(still, self._rest_time + dt, 0.0)
        self._rest = (self._rest_time > 0.0) & (self._rest_time >= c['rest_min_duration'])
        n = np.count_nonzero(self._rest)
        if self._lp_gyro is not None and n:
            self._zero_rate_update(self._lp_gyro - self._bg, None if n == self.M else self._rest)

    def _zero_rate_update(self, z, mask):
        """Apply the zero-rate update ``z = lp(y_g) - b_g``, ``H = [0, I, 0]``."""
        hz = self._hz
        np.copyto(hz[0:9], self._P_cols_g)  # P H^T
        np.copyto(hz[9], z)
        self._correct(hz[3:6] + self._R_zero_mat, mask=mask)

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
        np.multiply(self._q_col, self._q_row, out=self._qq44)
        cc = np.dot(self._A_mag, self._qq)
        r3 = cc[-3:]
        accepted = none.copy()
        if self._all_aligned:
            todo = self._ones.copy()
        else:
            todo = self._aligned.copy()
            yc = np.repeat(y[:, None], m, axis=1)
            na = ~self._aligned
            q_t, ok = self._triad(r3, yc)
            ok &= na
            q_t = np.where(np.einsum('im,im->m', q_t, self._q) < 0.0, -q_t, q_t)
            self._q[...] = np.where(ok, self._flip_sign(q_t), self._q)
            self._aligned |= ok
            self._all_aligned = bool(self._aligned.all())
            self._set_heading_sigma(self._v['initial_attitude_sigma'],
                                    ok & self._heading_sigma_differs)
            learn = ok & ~self._ref_known
            if learn.any():
                self._learn_mag_reference(r3, yc, learn)
            self._ref_samples = np.where(ok, 1.0, self._ref_samples)
            accepted |= ok
        yn = math.sqrt(float(y @ y))
        if not self._all_known:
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
            if self._mag_fixed:
                c_m = cc[0:3]
            else:
                if len(cc) < 12:  # a renewal of the fixed reference just now
                    cc = np.dot(self._A_mag, self._qq)
                c_m = np.einsum('ikm,km->im', cc[0:9].reshape(3, 3, m), self._m_world)
            accepted |= self._mag_correct(y, c_m, r3, todo, n)
        return accepted, skip

    def _mag_disturbance(self, y, yn, r3, gating):
        """Return the sets (M,) whose sample is skipped as disturbed (as ``AttitudeEKF``)."""
        c = self._c
        m = self.M
        t = self._time
        dip = np.dot(y, r3)
        dip /= -yn
        np.maximum(dip, -1.0, out=dip)
        np.minimum(dip, 1.0, out=dip)
        np.arcsin(dip, out=dip)
        strength = self._strength
        disturbed = None
        if self._ntol_n:
            x = np.abs(yn - strength)
            disturbed = x > c['mag_norm_tolerance'] * strength
            if self._ntol_n < m:
                disturbed &= self._ntol_on
        if self._dtol_n:
            x = np.abs(dip - self._dip) > c['mag_dip_tolerance']
            if self._dtol_n < m:
                x &= self._dtol_on
            disturbed = x if disturbed is None else disturbed | x
        if disturbed is None:
            disturbed = np.zeros(m, dtype=bool)
        quiet = gating & ~disturbed
        learn = quiet & self._ref_learn
        n_learn = np.count_nonzero(learn)
        if n_learn:
            n = self._ref_samples
            n += learn
            a = t - self._last_mag_time
            a /= -self._ref_tau
            np.fmin(a, 0.0, out=a)  # -dt / tau, 0 before the first sample (NaN)
            np.exp(a, out=a)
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
        if np.count_nonzero(bad) == 0:
            # Nothing disturbed: every gated set is quiet.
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
        n_renew = np.count_nonzero(renew)
        if n_renew:
            self._strength = np.where(renew, yn, self._strength)
            self._dip = np.where(renew, dip, self._dip)
            self._mag_fixed = False
            self._A_mag = self._A_mag_general
        if n_learn or n_renew:
            self._update_mag_reference()
        self._ref_samples = np.where(renew, 1.0, self._ref_samples)
        self._disturbed_since = np.where(quiet | renew, np.nan, since)
        skip = bad & ~renew
        self._last_mag_time = np.where(quiet | skip, t, self._last_mag_time)
        return skip

    def _mag_correct(self, y, c_m, r3, mask, n):
        """Apply the heading-only update in the ``n`` sets of ``mask``; return the applied sets.

        :param c_m: the model ``C(q) m`` (3, M); ``r3``: the world vertical in body axes (3, M).
        """
        m = self.M
        hq = np.dot(_SKEW2, c_m).reshape(3, 3, m)
        hm = self._hm
        pht = hm[0:9]
        np.einsum('ikm,jkm->ijm', self._P_cols_q, hq, out=pht)  # P H^T, H = [hq, 0, 0]
        s_mat = np.einsum('jkm,klm->jlm', hq, pht[0:3])
        s_mat += self._R_mag_mat
        s_inv, ok, n_ok, _ = _inv_sym3(s_mat)
        if n_ok < m:
            mask = mask & ok
            n = np.count_nonzero(mask)
            if not n:
                return mask
        np.subtract(y[:, None], c_m, out=hm[10])  # the innovations
        # K_q = r3 k^T with k = S^-1 a, a = (P H^T)[0:3]^T r3; the bias rows of K are zero.
        a = np.einsum('ilm,im->lm', pht[0:3], r3, out=hm[9])
        k = np.einsum('jlm,lm->jm', s_inv, a)
        vsz = np.einsum('ilm,lm->im', hm, k)  # [P H^T k; k^T S k = a^T k; z^T k]
        vv = vsz[0:9]
        sk = vsz[9]
        r3_col = r3[:, None]
        if n == m:
            p, pq, pqq, pqr, prq = self._P, self._P_rows_q, self._P_qq, self._P_qr, self._P_rq
        else:
            p = self._P.copy()
            pq, pqq, pqr, prq = p[0:3], p[0:3, 0:3], p[0:3, 3:9], p[3:9, 0:3]
        o = np.multiply(r3_col, vv[None], out=self._o)  # r3 vv^T (3, 9)
        pq -= o
        pqq -= o[:, 0:3].transpose(1, 0, 2)
        o = r3_col * r3[None]
        o *= sk
        pqq += o
        prq[...] = pqr.transpose(1, 0, 2)
        p81 = p.reshape(81, m)
        p81[_QQ_LOW] = p81[_QQ_UP]
        np.multiply(r3, vsz[10], out=self._p4[0:3])
        if n == m:
            self._rotate(self._q)
        else:
            np.copyto(self._P, p, where=mask)
            np.copyto(self._q, self._rotate(np.empty((4, m))), where=mask)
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
