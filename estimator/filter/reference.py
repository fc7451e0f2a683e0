"""The filter's readable reference: numpy in matrix form, on the arrays of ``layout``.

This module is the specification of the filter (``estimator.filter.kernel`` is its compiled
twin and is tested equal to it). It is written for reading against the seed note
(``seed-notes.md`` section 2, after Suh 2010) and ``doc/architecture.md`` ("The filter"), not for
speed; equation numbers (6.x) are those of the design note, which numbers its quaternion
algebra only: the filter's equations are named after section 2 of ``seed-notes.md``.

* Nominal state ``q = [e1, e2, e3, eta]`` (``C(q)`` maps world to body, eq. 6.15), biases
  ``b_g``, ``b_a``; error state ``x = [q_e, b_g, b_a]`` (9), covariance ``P``.
* Prediction: ``q <- normalise(q (x) exp_increment(w, dt))`` (``exact``) or Suh's third-order
  step (``suh3``); ``P <- F P F^T + Q_d`` with ``F = expm(A dt)`` in closed form,
  ``A = [[-[w x], -0.5 I, 0], 0, 0]`` (``skew``) or ``[[0, -0.5 I, 0], 0, 0]`` (``zero``).
* Updates: ``S = H P H^T + R``, ``K = P H^T S^-1``, Joseph's form
  ``P <- (I - K H) P (I - K H)^T + K R K^T``, reset ``q <- normalise(q (x) [q_e, 1])``.
  Accelerometer ``H_a = [2 [(C g) x], 0, I]``; magnetometer (heading only)
  ``H_m = [2 [(C m) x], 0, 0]`` with the gain's attitude rows projected by ``r3 r3^T``
  (``r3 = C(q) up``) and its bias rows zeroed; zero-rate update at rest ``H = [0, I, 0]``.
* Robustness: rest detection, world-frame accelerometer low-pass, Suh's
  adaptive external acceleration, NIS gate, magnetic reference learning, norm/dip gate and
  disturbance timeout, TRIAD heading alignment, initial heading sigma, sign flip.
* Input rules (``EstimatorCore``, README "Robustness"): the same checks in the same order
  with the same counters (``layout.REASONS``).

Everything the filter knows is in the state arrays (``state_f`` (M, NF), ``state_i`` (M, NI)
of ``layout.STATE_F`` / ``STATE_I``): nothing is kept between calls. The sets are independent
filters; each event is applied to each set in a plain loop over the sets around matrix code,
so sets may take different branches in the same step. The entry points ``reset`` and
``run_events`` have the signature of the kernel's (``estimator.filter._kernel``).

Threshold decisions (rest, gates, free fall, ...) use sums written out left to right
(``_dot3``) so that every backend decides them on the same bits. ``S^-1`` comes from the
Cholesky factor ``S = L L^T`` (accelerometer, zero rate: singular when a pivot is not
positive) or from the cofactors (magnetometer: singular when ``det S`` is not positive), as
the kernel decides it. Rounding differs from the kernel's unrolled arithmetic: the tests
hold q, P and the biases to 1e-12 after every event; with a stiff tuning (``accel_noise``
0.01, where the first update shrinks the attitude variance ~4000 times) q differs by up to
~7e-12 and the NIS by ~2e-10 relative.
"""

import functools
import math

import numpy as np

from estimator import quaternion as quat
from estimator.filter import layout

# Values no sensor of an AUV reports: the message is rejected (rad/s, m/s^2, T per component).
PLAUSIBLE_GYRO, PLAUSIBLE_ACCEL, PLAUSIBLE_MAG = (layout.PLAUSIBLE_GYRO, layout.PLAUSIBLE_ACCEL,
                                                  layout.PLAUSIBLE_MAG)
# A field used for heading needs a horizontal part of at least this fraction of its norm.
MIN_HORIZONTAL_FRACTION = 1e-3
# Below this |w| dt the closed form of F uses its Taylor series (relative truncation < 1e-18).
SMALL_ANGLE = 1e-2
# Below this half angle |w| dt / 2 the increment's sin(x)/x uses its series.
SMALL_HALF_ANGLE = 1e-4
# Suh's M: number of accelerometer innovations of the adaptive estimate.
EXTERNAL_ACCEL_WINDOW = 3
# An accelerometer reading below this norm gives no tilt (``filter_initialize``).
MIN_TILT_NORM = 1e-9

R = layout.REASON
EYE3 = np.eye(3)
EYE9 = np.eye(9)

# The filter's update outcomes (``UpdateResult.reason``) as the core counts them.
_ACCEL_REASON = {'ok': R['ok'], 'nis_gate': R['accel_nis_gate'],
                 'singular_innovation_covariance': R['accel_singular_innovation_covariance'],
                 'non_finite': R['accel_non_finite']}
_MAG_REASON = {'ok': R['ok'], 'heading_aligned': R['heading_aligned'],
               'mag_disabled': R['mag_disabled'], 'mag_disturbed': R['mag_disturbed'],
               'degenerate': R['mag_degenerate'], 'non_finite': R['mag_non_finite'],
               'singular_innovation_covariance': R['mag_singular_innovation_covariance']}


# Both sides of every threshold of the filter, as ``_reached`` names them; the tests' coverage
# guard checks that their runs reached each (``trace_branches``).
BRANCHES = (
    'F: series', 'F: closed form',                     # |w| dt < SMALL_ANGLE
    'increment: series', 'increment: closed form',     # |w| dt / 2 < SMALL_HALF_ANGLE
    'S: positive definite', 'S: singular',             # accelerometer / zero-rate update
    'mag S: invertible', 'mag S: singular',            # magnetometer update
    'NIS: passed', 'NIS: gated',                       # accel_nis_gate > 0
    'rest: moving', 'rest: at rest',                   # rest detector
    'mag: undisturbed', 'mag: disturbed', 'mag: reference renewed',  # norm/dip gate, timeout
    'heading: aligned', 'heading: degenerate',         # TRIAD at the first field
    'init: TRIAD', 'init: zero heading',               # TRIAD at the initialisation
    'adaptive: none', 'adaptive: external',            # Suh's external acceleration
    'gap: bridged', 'gap: inconsistent',               # NIS after a gap > gap_nis_threshold
)
_trace = None
# The branches of the magnetic disturbance rules added after ``BRANCHES`` (new field, rejection
# budget, heading variance while rejected), traced apart (``trace_mag_branches``) so that their
# own tests check them (``test/test_mag_disturbance.py``).
MAG_BRANCHES = (
    'new field: candidate restarted', 'new field: rotating', 'new field: not rotating',
    'new field: adopted', 'rejection: rejected', 'rejection: reduced gain',
    'rejection: heading variance grown',
)
_mag_trace = None


def trace_branches(counter):
    """Count every branch reached (``BRANCHES``) into ``counter`` (a dict), or stop (None)."""
    global _trace
    _trace = counter


def trace_mag_branches(counter):
    """Count every ``MAG_BRANCHES`` branch reached into ``counter`` (a dict), or stop (None)."""
    global _mag_trace
    _mag_trace = counter


def _reached(branch):
    if _trace is not None:
        _trace[branch] = _trace.get(branch, 0) + 1


def _reached_mag(branch):
    if _mag_trace is not None:
        _mag_trace[branch] = _mag_trace.get(branch, 0) + 1


# ----------------------------------------------------------------------------- access


def _field_info(block):
    return {f.name: (block.offset[f.name], f.size, f.shape) for f in block.fields}


_INFO = {b.name: _field_info(b) for b in (layout.PARAMS, layout.COEFFS)}
_STATE_INFO = {**{n: (0,) + v for n, v in _field_info(layout.STATE_F).items()},
               **{n: (1,) + v for n, v in _field_info(layout.STATE_I).items()}}


class _Row:
    """Named access to one set's row of params or coeffs (scalars as floats, else views)."""

    __slots__ = ('_row', '_info')

    def __init__(self, block, row):
        self._row = row
        self._info = _INFO[block.name]

    def __getattr__(self, name):
        o, n, shape = self._info[name]
        return self._row[o].item() if not shape else self._row[o:o + n].reshape(shape)


class _SetState:
    """One set's state by field name, read and written in the arrays.

    ``x.q`` is a view of its (4,) field, ``x.time`` a float, ``x.at_rest`` an int; assignment
    writes into the arrays (``x.time += dt``, ``x.P = p``).
    """

    __slots__ = ('_rows',)

    def __init__(self, f_row, i_row):
        object.__setattr__(self, '_rows', (f_row, i_row))

    def __getattr__(self, name):
        which, o, n, shape = _STATE_INFO[name]
        row = self._rows[which]
        return row[o].item() if not shape else row[o:o + n].reshape(shape)

    def __setattr__(self, name, value):
        which, o, n, shape = _STATE_INFO[name]
        row = self._rows[which]
        if not shape:
            row[o] = value
        else:
            row[o:o + n].reshape(shape)[...] = value

    def count(self, reason, event):
        """Count ``reason`` (a ``layout.REASONS`` name) in the counters; note it in ``event``."""
        self._rows[1][layout.STATE_I.offset['counters'] + R[reason]] += 1
        event.last = R[reason]


class _Run:
    """What a run shares: the decoded switches and input rules."""

    def __init__(self, switches, rules):
        sw = np.asarray(switches, dtype=np.int64)
        for name in layout.SWITCHES.names():
            setattr(self, name, layout.switch(sw, name))
        ru = np.asarray(rules, dtype=np.float64)
        for name in layout.RULES.names():
            f = layout.RULES.by_name[name]
            v = ru[layout.RULES.slice(name)]
            setattr(self, name, float(v[0]) if not f.shape else v.reshape(f.shape).copy())
        self.mag_calibrated = mag_calibration_on(self.mag_hard_iron, self.mag_soft_iron)


@functools.lru_cache(maxsize=64)
def _run(switches, rules):
    """Return the ``_Run`` of the switches' and rules' bytes (decoded once per run)."""
    return _Run(np.frombuffer(switches, dtype=np.int64), np.frombuffer(rules, dtype=np.float64))


class _Event:
    """The outcome of one event for one set: the last reason counted (-1: none)."""

    __slots__ = ('last',)

    def __init__(self):
        self.last = -1


class _Set:
    """One filter set: its state ``x``, params ``p``, coeffs ``c`` and the run's ``sw``."""

    def __init__(self, run, params_row, coeffs_row, f_row, i_row):
        self.sw = run
        self.p = _Row(layout.PARAMS, params_row)
        self.c = _Row(layout.COEFFS, coeffs_row)
        self.x = _SetState(f_row, i_row)


# ----------------------------------------------------------------------------- algebra


def _dot3(a, b):
    """Return ``a . b`` of two 3-vectors summed left to right (thresholds: same bits)."""
    return float(a[0]) * float(b[0]) + float(a[1]) * float(b[1]) + float(a[2]) * float(b[2])


def _norm3(a):
    """Return ``|a|`` of a 3-vector as ``sqrt(_dot3(a, a))``."""
    return math.sqrt(_dot3(a, a))


def _finite(a):
    """Return True when every element is finite."""
    return bool(np.all(np.isfinite(a)))


def skew(p):
    """Return ``[p x]`` (eq. 6.2): ``[p x] v = p x v``."""
    return np.array(((0.0, -p[2], p[1]), (p[2], 0.0, -p[0]), (-p[1], p[0], 0.0)))


def cross(a, b):
    """Return ``a x b`` of two 3-vectors (``[a x] b``)."""
    return np.array((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]))


def _join(vector, scalar):
    """Return the quaternion ``[vector, scalar]`` (4,)."""
    return np.array((vector[0], vector[1], vector[2], scalar))


def dcm(q):
    """Return ``C(q) = (eta^2 - e.e) I + 2 e e^T - 2 eta [e x]`` (eq. 6.15), world to body."""
    e, eta = q[0:3], q[3]
    return (eta * eta - e @ e) * EYE3 + 2.0 * np.outer(e, e) - 2.0 * eta * skew(e)


def qmul(a, b):
    """Return ``a (x) b``, Hamilton's product in the scalar-last order (seed note section 1).

    ``a (x) b = [a0 b_e + b0 a_e + a_e x b_e, a0 b0 - a_e . b_e]`` with ``a0``, ``b0`` the
    scalar parts.
    """
    ae, a0, be, b0 = a[0:3], a[3], b[0:3], b[3]
    return _join(a0 * be + b0 * ae + cross(ae, be), a0 * b0 - ae @ be)


def exp_increment(w, dt):
    """Return ``[w / |w| sin(|w| dt / 2), cos(|w| dt / 2)]``, the rotation of ``w`` held ``dt``.

    ``sin(h) / |w|`` is the series ``dt / 2 (1 - h^2 / 6)`` for ``h = |w| dt / 2`` below
    ``SMALL_HALF_ANGLE``.
    """
    rate = _norm3(w)
    half = 0.5 * rate * dt
    if half < SMALL_HALF_ANGLE:
        _reached('increment: series')
        sinc = 0.5 * dt * (1.0 - half * half / 6.0)
    else:
        _reached('increment: closed form')
        sinc = math.sin(half) / rate
    return _join(w * sinc, math.cos(half))


def suh3_increment(w, w_prev, dt):
    """Return ``p`` with Suh's third-order step ``M q = q (x) p`` (``quaternion``'s).

    ``p = [(3/4 T - |w|^2 T^3 / 48) w - T/4 w_prev - T^2 / 24 (w x w_prev),
    1 - |w|^2 T^2 / 6 + T^2 / 24 (w . w_prev)]`` (from ``Omega(w) q = q (x) [w, 0]``).
    """
    w2 = w @ w
    t2 = dt * dt
    vec = (0.75 * dt - w2 * t2 * dt / 48.0) * w - 0.25 * dt * w_prev - \
        t2 / 24.0 * cross(w, w_prev)
    return _join(vec, 1.0 - w2 * t2 / 6.0 + t2 / 24.0 * (w @ w_prev))


def _normalise(q):
    return q / math.sqrt(q @ q)


def transition(w, dt, skew_block):
    """Return ``F = expm(A dt)`` (9, 9) for ``A = [[A11, -0.5 I, 0], 0, 0]`` held over ``dt``.

    ``skew`` (``A11 = -[w x]``): ``F11 = exp(-[w x] dt) = I - s1 [w x] + c1 [w x]^2``
    (Rodrigues), ``F12 = -0.5 int_0^dt exp(-[w x] s) ds = -0.5 (dt I - c1 [w x] + s2 [w x]^2)``
    with ``s1 = sin(theta) / |w|``, ``c1 = (1 - cos(theta)) / |w|^2``,
    ``s2 = (dt - s1) / |w|^2``, ``theta = |w| dt`` (Taylor series below ``SMALL_ANGLE``).
    ``zero`` (``A11 = 0``): ``F11 = I``, ``F12 = -0.5 dt I``. The bias rows are the identity.
    """
    f = np.eye(9)
    if not skew_block:
        f[0:3, 3:6] = -0.5 * dt * EYE3
        return f
    rate2 = _dot3(w, w)
    theta2 = rate2 * dt * dt
    if theta2 < SMALL_ANGLE ** 2:
        _reached('F: series')
        s1 = dt * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0))
        c1 = dt * dt * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0))
        s2 = dt ** 3 * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0))
    else:
        _reached('F: closed form')
        rate = math.sqrt(rate2)
        s1 = math.sin(rate * dt) / rate
        c1 = (1.0 - math.cos(rate * dt)) / rate2
        s2 = (dt - s1) / rate2
    wx = skew(w)
    wx2 = wx @ wx
    f[0:3, 0:3] = EYE3 - s1 * wx + c1 * wx2
    f[0:3, 3:6] = -0.5 * (dt * EYE3 - c1 * wx + s2 * wx2)
    return f


def process_noise(dt, c, continuous):
    """Return ``Q_d`` (9, 9) of one step ``dt`` (``doc/architecture.md``, "Process noise").

    ``continuous``: ``Q_d = int_0^dt F G Q_c G^T F^T`` with the rotation neglected in the bias
    terms: ``Q11 = (qg dt + qbg dt^3 / 12) I``, ``Q12 = -qbg dt^2 / 4 I``, ``Q22 = qbg dt I``,
    ``Q33 = qba dt I`` (``qg = gyro_noise^2 / 4``: ``w = [-0.5 n_g, n_bg, n_ba]``);
    ``per_step``: ``diag(qg, qbg, qba)`` whatever ``dt`` (the note's reference code).
    """
    q = np.zeros((9, 9))
    if continuous:
        q11 = c.qg * dt + c.qbg * dt ** 3 / 12.0
        q12, q22, q33 = -0.25 * c.qbg * dt * dt, c.qbg * dt, c.qba * dt
    else:
        q11, q12, q22, q33 = c.qg, 0.0, c.qbg, c.qba
    q[0:3, 0:3] = q11 * EYE3
    q[0:3, 3:6] = q[3:6, 0:3] = q12 * EYE3
    q[3:6, 3:6] = q22 * EYE3
    q[6:9, 6:9] = q33 * EYE3
    return q


def _symmetric(a):
    return 0.5 * (a + a.T)


def inverse_by_cholesky(s):
    """Return ``S^-1 = L^-T L^-1`` from the Cholesky factor ``S = L L^T``, or None.

    None when a pivot ``s_jj - sum_k<j l_jk^2`` (subtracted in that order) is not positive
    and finite: ``S`` is not positive definite.

    :param s: symmetric (3, 3); its lower triangle is read.
    """
    low = np.zeros((3, 3))
    for j in range(3):
        pivot = s[j, j]
        for k in range(j):
            pivot -= low[j, k] * low[j, k]
        if not (pivot > 0.0 and math.isfinite(pivot)):
            return None
        low[j, j] = math.sqrt(pivot)
        for i in range(j + 1, 3):
            v = s[i, j]
            for k in range(j):
                v -= low[i, k] * low[j, k]
            low[i, j] = v / low[j, j]
    low_inv = np.linalg.inv(low)
    return low_inv.T @ low_inv


def inverse_by_cofactors(s):
    """Return ``S^-1 = adj(S) / det(S)``, or None when ``det S`` is not positive and finite.

    ``det S`` by cofactors of the first row.

    :param s: symmetric (3, 3); its upper triangle is read.
    """
    a, b, c, d, e, f = s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if not (det > 0.0 and math.isfinite(det)):
        return None
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array(((c00, c01, c02), (c01, c11, c12), (c02, c12, c22))) / det


# ----------------------------------------------------------------------------- filter


def _mag_reference_update(st):
    """Set ``m = strength (cos(dip) north - sin(dip) up)`` (world; NaN while not learned)."""
    x, c = st.x, st.c
    if math.isnan(x.mag_strength):
        x.mag_ref = np.nan
        return
    x.mag_ref = x.mag_strength * (math.cos(x.mag_dip) * c.mag_north - math.sin(x.mag_dip) * c.up)


# The fields the filter's reset sets, and their values
# (NaN: None). P and the magnetic reference follow the settings (``filter_reset``).
FILTER_RESET = {
    'initialized': 0, 'q': (0.0, 0.0, 0.0, 1.0), 'gyro_bias': 0.0, 'accel_bias': 0.0,
    'has_gyro_prev': 0, 'heading_aligned': 0, 'last_accel_reason': -1, 'last_mag_reason': -1,
    'time': 0.0, 'last_accel_time': np.nan, 'has_lp_gyro': 0, 'rest_gyro_ok': 0,
    'rest_time': 0.0, 'at_rest': 0, 'innovations': 0.0, 'n_innovations': 0,
    'external_accel': 0, 'R_external': 0.0, 'mag_disturbed': 0, 'mag_disturbed_since': np.nan,
    'mag_reference_samples': 1, 'last_mag_time': np.nan, 'skipped_nis': 0,
    'skipped_mag_disturbed': 0, 'zero_rate_updates': 0, 'external_accel_updates': 0,
    'mag_reference_renewals': 0,
    'mag_candidate_strength': np.nan, 'mag_candidate_dip': np.nan, 'mag_candidate_time': 0.0,
    'has_mag_lp_gyro': 0, 'mag_rejection_time': 0.0, 'mag_new_field_renewals': 0,
    'mag_reduced_gain_updates': 0,
    'mag_reference_renewals': 0, 'accel_gated_since': np.nan, 'accel_gate_timeouts': 0,
    'accel_external_power': 0.0,
}


def filter_reset(st):
    """Reset the filter: uninitialised, identity attitude, zero biases, ``P = P0``.

    Fields whose validity flag is cleared (``gyro_prev``, ``lp_gyro``, ...) keep their values.
    """
    x, p, c = st.x, st.p, st.c
    for name, value in FILTER_RESET.items():
        setattr(x, name, value)
    x.P = np.diag(np.repeat(c.p0, 3))  # diag((sigma_att / 2)^2, sigma_bg^2, sigma_ba^2)
    # The magnetic reference: learned again, or the configured one.
    if st.sw.learn_magnetic_reference:
        x.mag_strength = x.mag_dip = np.nan
    else:
        x.mag_strength = p.magnetic_field_strength
        x.mag_dip = p.magnetic_dip
    _mag_reference_update(st)
    _scale_reset(st)


def _scale_reset(st):
    """Reset the online gyro scale: ``s = 0``, ``V = 0``, ``P_s = gyro_scale_sigma^2 I``."""
    x, sig = st.x, st.p.gyro_scale_sigma
    x.gyro_scale_error = np.zeros(3)
    x.gyro_scale_sensitivity = np.zeros((9, 3))
    x.gyro_scale_covariance = (sig * sig) * EYE3


def _flip_sign(x):
    if x.q[3] < 0.0:
        x.q = -x.q


def triad(st, r3, m):
    """Return the TRIAD attitude of the body vertical ``r3`` and the field ``m``, or None.

    ``C = [r3, b2, r3 x b2] [up, north, up x north]^T`` maps the world's up to ``r3`` and
    magnetic north to ``b2``, the direction of ``m``'s horizontal part ``m - (m . r3) r3``;
    None when that part is below ``MIN_HORIZONTAL_FRACTION`` of ``|m|``.
    """
    h = m - _dot3(m, r3) * r3
    hn, mn = _norm3(h), _norm3(m)
    if mn == 0.0 or hn < MIN_HORIZONTAL_FRACTION * mn:
        return None
    b2 = h / hn
    body = np.column_stack([r3, b2, cross(r3, b2)])
    world = np.column_stack([st.c.up, st.c.mag_north, st.c.mag_west])
    return quat.from_matrix(body @ world.T)


def _learn_mag_reference(st, r3, m):
    """Take the strength ``|m|`` and the dip ``asin(-m . r3 / |m|)`` of ``m`` as the reference."""
    x = st.x
    mn = _norm3(m)
    x.mag_strength = mn
    x.mag_dip = math.asin(min(1.0, max(-1.0, -_dot3(m, r3) / mn)))
    _mag_reference_update(st)


def set_heading_sigma(st, sigma):
    """Give the attitude error about the world vertical ``v = C(q) up`` the std ``sigma``.

    With ``proj = I - v v^T``: ``P_qx <- proj P_qx``, ``P_qq <- proj P_qq proj +
    sigma^2 / 4 v v^T`` (``q_e`` is half the rotation angle). Nothing when the initial heading
    and attitude sigmas are equal.
    """
    x, p = st.x, st.p
    if p.initial_heading_sigma == p.initial_attitude_sigma:
        return
    v = dcm(x.q) @ st.c.up
    _project_attitude(x, EYE3 - np.outer(v, v), 0.25 * sigma * sigma * np.outer(v, v))


def set_tilt_sigma(st, sigma):
    """Give the attitude error about the horizontal axes (the tilt) the std ``sigma``.

    The complement of ``set_heading_sigma``: ``proj = v v^T`` keeps the heading part and
    its correlations, the tilt part becomes ``sigma^2 / 4 (I - v v^T)``, uncorrelated with the
    heading and the biases.
    """
    v = dcm(st.x.q) @ st.c.up
    _project_attitude(st.x, np.outer(v, v), 0.25 * sigma * sigma * (EYE3 - np.outer(v, v)))


def _project_attitude(x, proj, add):
    """Set ``P_qx <- proj P_qx``, ``P_qq <- proj P_qq proj + add`` (x: the biases)."""
    pm = x.P.copy()
    pm[0:3, 3:9] = proj @ pm[0:3, 3:9]
    pm[3:9, 0:3] = pm[0:3, 3:9].T
    pm[0:3, 0:3] = _symmetric(proj @ pm[0:3, 0:3] @ proj) + add
    x.P = pm


def filter_initialize(st, accel, mag):
    """Initialise: tilt from ``accel``, heading from ``mag`` (TRIAD) or zero.

    :param accel: specific force, m/s^2, body (3,).
    :param mag: field, T, body (3,), or None.
    :returns: False when ``accel`` gives no tilt (nothing changed).
    """
    x, c = st.x, st.c
    norm = _norm3(accel)
    if norm < MIN_TILT_NORM:
        return False
    has_prev, prev = x.has_gyro_prev, x.gyro_prev.copy()
    filter_reset(st)
    x.has_gyro_prev, x.gyro_prev = has_prev, prev  # a sample given to predict before
    r3 = accel / norm  # the world's up in body axes
    q = triad(st, r3, mag) if mag is not None and st.sw.use_mag else None
    _reached('init: zero heading' if q is None else 'init: TRIAD')
    if q is None:
        # Zero heading: roll and pitch (to_euler's) of the body z axis z_b = C e_z.
        z_b = r3 * c.up[2]
        roll = math.atan2(z_b[1], z_b[2])
        pitch = math.asin(min(1.0, max(-1.0, -z_b[0])))
        q = quat.from_euler(roll, pitch, 0.0)
    else:
        x.heading_aligned = 1
        if math.isnan(x.mag_strength):
            _learn_mag_reference(st, r3, mag)
    x.q = q
    if st.sw.sign_flip:
        _flip_sign(x)
    if not x.heading_aligned:
        set_heading_sigma(st, st.p.initial_heading_sigma)
    x.lp_accel = accel
    x.accel_world_lp = dcm(x.q).T @ accel
    x.last_accel_time = 0.0
    x.initialized = 1
    return True


def filter_predict(st, gyro, dt, bridge=False):
    """Predict: propagate ``q`` and ``P`` over a step ``dt`` ending at ``gyro``.

    ``exact``: the rate ``w = y_g - b_g`` (``y_g`` the mean of the previous and this sample,
    or this one) held over the step; ``suh3``: Suh's step of this and the previous sample.
    ``bridge`` (a bridged IMU gap): ``exact`` with the mean of the gap's two end samples,
    whatever ``integrator`` and ``gyro_step_rate`` say (Suh's step and a single sample are
    accurate over a sample period only, not over a gap). With ``gyro_scale_*`` the sample is
    first scale-calibrated (``scale_gyro``); everything after (the previous sample kept, the
    rest and rotation windows) sees the calibrated one.

    :param gyro: raw gyro, rad/s, body (3,).
    :param dt: step, s, > 0.
    :param bridge: True for the step across a bridged gap.
    """
    x, sw = st.x, st.sw
    if gyro_scale_on(st.p):
        gyro = scale_gyro(st.p, gyro)
    if st.p.gyro_scale_sigma > 0.0:
        gyro = gyro * (1.0 + x.gyro_scale_error)
    prev = x.gyro_prev.copy() if x.has_gyro_prev else None
    x.gyro_prev, x.has_gyro_prev = gyro, 1
    if not x.initialized:
        return
    bg = x.gyro_bias.copy()
    if sw.integrator == 'exact' or bridge:
        mean = sw.gyro_step_rate == 'mean' or bridge
        y = 0.5 * (gyro + prev) if mean and prev is not None else gyro
        if st.p.gyro_delay > 0.0 and prev is not None and not bridge:
            y = _delayed_rate(st, gyro, prev, dt)
        w = y - bg
        q = _normalise(qmul(x.q, exp_increment(w, dt)))
    else:
        w = gyro - bg
        w_prev = w if prev is None else prev - bg
        q = _normalise(qmul(x.q, suh3_increment(w, w_prev, dt)))
    if sw.sign_flip and q[3] < 0.0:
        q = -q
    x.q = q
    x.time += dt
    if sw.rest_detection:
        _rest_gyro_window(st, gyro, dt)
    if sw.use_mag and st.p.mag_new_field_time > 0.0:
        _mag_rotation_window(st, gyro, dt)
    f = transition(w, dt, sw.a_matrix_block == 'skew')
    x.P = _symmetric(f @ x.P @ f.T + process_noise(dt, st.c, sw.process_noise == 'continuous'))
    if scale_tracked(st.p):
        _scale_propagate(st, f, w + bg)
    if st.p.gyro_rate_noise > 0.0:
        _add_rate_noise(st, w, dt)


def scale_tracked(p):
    """Return True when the sensitivity ``V`` to the gyro scale errors is propagated.

    ``gyro_scale_sigma`` (the online estimate) or ``published_gyro_scale_sigma`` (its consider
    term in the published covariance, learning nothing) above 0.
    """
    return p.gyro_scale_sigma > 0.0 or p.published_gyro_scale_sigma > 0.0


def gyro_scale_on(p):
    """Return True unless ``gyro_scale_x``, ``_y`` and ``_z`` are all 1 (the default: off)."""
    return p.gyro_scale_x != 1.0 or p.gyro_scale_y != 1.0 or p.gyro_scale_z != 1.0


def scale_gyro(p, gyro):
    """Return the scale-calibrated gyro ``(s_x y_x, s_y y_y, s_z y_z)`` (``gyro_scale_*``).

    :param p: the set's parameters.
    :param gyro: raw gyro, rad/s, body (3,).
    """
    return np.array((p.gyro_scale_x * gyro[0], p.gyro_scale_y * gyro[1],
                     p.gyro_scale_z * gyro[2]))


def _scale_propagate(st, f, y):
    """Propagate the sensitivity ``V`` of the error state to the scale errors over a step.

    ``V <- F V + G``, ``G = [-F12 diag(y); 0; 0]``: a scale error ``ds`` is the rate error
    ``diag(y) ds`` (``y`` the step's rate before the bias, rad/s, body), which enters the
    half-angle error as a bias error of opposite sign does (``F12``).

    :param f: the step's transition matrix (9, 9).
    :param y: the step's rate ``w + b_g``, rad/s, body (3,).
    """
    x = st.x
    v = f @ x.gyro_scale_sensitivity
    v[0:3] -= f[0:3, 3:6] * y
    x.gyro_scale_sensitivity = v


def _scale_update(st, k, h, r, z, learn):
    """Return the correction ``dx`` (9) of an update with the online gyro scale on.

    Friedland's two-stage filter: with ``H_s = H V`` and ``S = H P H^T + R``, the scale gain
    ``K_s = P_s H_s^T (S + H_s P_s H_s^T)^-1`` (``learn``), ``ds = K_s z``, ``s += ds``,
    ``P_s -= K_s H_s P_s``; ``V <- U = V - K H_s``; ``dx = K z + U ds``. Without ``learn``
    (the heading-only magnetometer correction: it turns the heading only) ``ds = 0``. Called
    before ``P`` is updated.

    :param k: the filter's gain (9, 3); ``h`` (3, 9), ``r`` (3, 3), ``z`` (3) its update's.
    :param learn: True to update ``s`` from this innovation.
    """
    x = st.x
    v, ps = x.gyro_scale_sensitivity, x.gyro_scale_covariance
    hs = h @ v
    u = v - k @ hs
    x.gyro_scale_sensitivity = u
    dx = k @ z
    if not learn:
        return dx
    s_inv = inverse_by_cofactors(_symmetric(h @ x.P @ h.T + r + hs @ ps @ hs.T))
    if s_inv is None:
        return dx
    ks = ps @ hs.T @ s_inv
    ds = ks @ z
    x.gyro_scale_error = x.gyro_scale_error + ds
    x.gyro_scale_covariance = _symmetric(ps - ks @ hs @ ps)
    return dx + u @ ds


def _delayed_rate(st, gyro, prev, dt):
    """Return the rate of a step whose gyro samples lag their stamps by ``gyro_delay`` d.

    ``0.5 (y_k + y_k-1) + d (y_k - y_k-1) / dt``: the two samples interpolated (or
    extrapolated) at the step's midpoint plus ``d``, where the true rate of the midpoint is
    when ``y_k = w(t_k - d)``.

    :param gyro: this sample ``y_k``; ``prev``: the previous one, rad/s, body (3,).
    :param dt: step, s, > 0.
    """
    return 0.5 * (gyro + prev) + (st.p.gyro_delay / dt) * (gyro - prev)


def _add_rate_noise(st, w, dt):
    """Add the rate-proportional tilt random walk to the attitude block of ``P``.

    ``P11 += 0.25 (k |w|)^2 dt (I - u u^T)`` (``k = gyro_rate_noise``, ``u = C(q) e_z`` the
    world vertical in body axes; 0.25: the error state is the half-angle vector, as
    ``qg = gyro_noise^2 / 4``): a gyro scale-factor or misalignment error ``s`` turns the
    attitude by ``s |w| dt`` per step, unknown in sign and axis. Only its tilt part is added:
    the accelerometer corrects it; a heading variance grown with every turn would let a
    disturbed magnetometer (9D) and the tilt's correlations with the gyro bias (6D) turn the
    heading.

    :param w: the bias-corrected rate of the step, rad/s, body (3,).
    :param dt: step, s.
    """
    k = st.p.gyro_rate_noise
    v = 0.25 * (k * k) * _dot3(w, w) * dt
    x = st.x
    u = dcm(x.q)[:, 2]
    x.P = x.P.copy()
    x.P[0:3, 0:3] += v * (EYE3 - np.outer(u, u))


def _rest_gyro_window(st, y, dt):
    """Low-pass the raw gyro (``a = exp(-dt / tau)``) and decide the gyro half of rest.

    Rest needs ``|lp| < thr`` and ``|y - lp| < thr`` (``rest_gyro_threshold``).
    """
    x, p = st.x, st.p
    if x.has_lp_gyro:
        a = math.exp(-dt / p.rest_filter_time_constant)
        lp = a * x.lp_gyro + (1.0 - a) * y
    else:
        lp = y
    x.lp_gyro, x.has_lp_gyro = lp, 1
    thr2 = p.rest_gyro_threshold ** 2
    d = y - lp
    x.rest_gyro_ok = int(_dot3(lp, lp) < thr2 and _dot3(d, d) < thr2)


def _mag_rotation_window(st, y, dt):
    """Low-pass the raw gyro for the new-field rule: ``lp <- a lp + (1 - a) y``.

    ``a = exp(-dt / rest_filter_time_constant)`` (VQF's rest low-pass); the first sample
    initialises it.
    """
    x = st.x
    if x.has_mag_lp_gyro:
        a = math.exp(-dt / st.p.rest_filter_time_constant)
        x.mag_lp_gyro = a * x.mag_lp_gyro + (1.0 - a) * y
    else:
        x.mag_lp_gyro = y
    x.has_mag_lp_gyro = 1


def _rest_accel_window(st, y, dt):
    """Low-pass the accelerometer, update the rest time, apply the zero-rate update at rest.

    At rest for ``rest_min_duration`` the low-passed raw gyro measures the gyro bias:
    ``z = lp(y_g) - b_g``, ``H = [0, I, 0]``, ``R = zero_rate_noise^2 I``.
    """
    x, p = st.x, st.p
    a = math.exp(-dt / p.rest_filter_time_constant)
    lp = a * x.lp_accel + (1.0 - a) * y
    x.lp_accel = lp
    d = y - lp
    if x.rest_gyro_ok and _dot3(d, d) < p.rest_accel_threshold ** 2:
        x.rest_time += dt
    else:
        x.rest_time = 0.0
    x.at_rest = int(x.rest_time > 0.0 and x.rest_time >= p.rest_min_duration)
    _reached('rest: at rest' if x.at_rest else 'rest: moving')
    if x.at_rest and x.has_lp_gyro:
        h = np.zeros((3, 9))
        h[:, 3:6] = EYE3
        accepted, _, _ = _correct(st, x.lp_gyro - x.gyro_bias, h, st.c.r_zero_rate * EYE3)
        if accepted:
            x.zero_rate_updates += 1


def _lowpass_world(st, y, dt):
    """Return ``C lp`` after ``lp <- a lp + (1 - a) C_d^T y`` (world frame, ``C = C(q)``).

    ``C_d`` is ``C``, or with ``accel_delay`` the attitude that much earlier (``_delayed_dcm``).

    Also low-passes the power of the specific force about it, ``pow <- a pow + (1 - a)
    |C^T y - lp|^2`` (``accel_external_power``).
    """
    x = st.x
    cm = dcm(x.q)
    cw = _delayed_dcm(st) if st.p.accel_delay > 0.0 else cm
    a = math.exp(-dt / st.p.accel_lowpass_time_constant)
    yw = cw.T @ y
    lp = a * x.accel_world_lp + (1.0 - a) * yw
    x.accel_world_lp = lp
    d = yw - lp
    x.accel_external_power = a * x.accel_external_power + (1.0 - a) * _dot3(d, d)
    return cm @ lp


def _delayed_dcm(st):
    """Return ``C`` of the attitude ``accel_delay`` d before now: ``q (x) exp(-w d)``.

    ``w`` = the latest raw gyro sample minus the gyro bias (rad/s, body); the rotation as in
    ``filter_predict``'s exact step (``exp_increment``, normalised).
    """
    x = st.x
    w = x.gyro_prev - x.gyro_bias
    return dcm(_normalise(qmul(x.q, exp_increment(-w, st.p.accel_delay))))


def _apply_error(st, dx):
    """Fold the error estimate ``dx = [q_e, d b_g, d b_a]`` (9) into the nominal state.

    ``q <- normalise(q (x) [q_e, 1])`` (sign flipped when on and ``eta < 0``), biases ``+=``
    their corrections.
    """
    x = st.x
    q = _normalise(qmul(x.q, _join(dx[0:3], 1.0)))
    if st.sw.sign_flip and q[3] < 0.0:
        q = -q
    x.q = q
    x.gyro_bias = x.gyro_bias + dx[3:6]
    x.accel_bias = x.accel_bias + dx[6:9]


def _joseph(pm, k, h, r):
    """Return Joseph's form ``(I - K H) P (I - K H)^T + K R K^T`` (valid for any gain K)."""
    a = EYE9 - k @ h
    return _symmetric(a @ pm @ a.T + k @ r @ k.T)


def _correct(st, z, h, r, gate=0.0):
    """Apply the Kalman correction of the innovation ``z`` (3) with ``H = h``, ``R = r``.

    ``S = H P H^T + R`` (symmetrised); not positive definite: rejected
    (``singular_innovation_covariance``). NIS ``z^T S^-1 z`` above ``gate > 0``: rejected
    (``nis_gate``). Else ``K = P H^T S^-1``, Joseph's form, and the reset with ``K z``.

    :returns: ``(accepted, reason, nis)``.
    """
    terms = _gain_terms(st.x.P, h, r, inverse_by_cholesky, ('S: positive definite',
                                                            'S: singular'))
    if terms is None:
        return False, 'singular_innovation_covariance', math.nan
    pht, s_inv = terms
    nis = float(z @ s_inv @ z)
    if gate > 0.0:
        if nis > gate:
            _reached('NIS: gated')
            return False, 'nis_gate', nis
        _reached('NIS: passed')
    _apply_gain(st, pht @ s_inv, h, r, z)  # K = P H^T S^-1
    return True, 'ok', nis


def _gain_terms(pm, h, r, inverse, branches):
    """Return ``P H^T`` (9, 3) and ``S^-1`` of ``S = H P H^T + R`` (symmetrised), or None.

    :param inverse: ``inverse_by_cholesky`` or ``inverse_by_cofactors``: None when ``S`` is
        singular for it.
    :param branches: the names of the two outcomes (inverted, singular).
    """
    hp = h @ pm
    s_inv = inverse(_symmetric(hp @ h.T + r))
    _reached(branches[1] if s_inv is None else branches[0])
    return None if s_inv is None else (hp.T, s_inv)


def _apply_gain(st, k, h, r, z, learn=True):
    """Apply the gain ``K`` (9, 3): Joseph's form for ``P``, then the reset with ``K z``.

    With the online gyro scale (``gyro_scale_sigma``) the correction is ``_scale_update``'s
    (``learn``: see there); with ``published_gyro_scale_sigma`` alone it corrects ``V`` and
    learns nothing.
    """
    if scale_tracked(st.p):
        dx = _scale_update(st, k, h, r, z, learn and st.p.gyro_scale_sigma > 0.0)
    else:
        dx = k @ z
    st.x.P = _joseph(st.x.P, k, h, r)
    _apply_error(st, dx)


def _adapt_external_accel(st, z, h, r):
    """Return ``R`` plus Suh's adaptive external-acceleration covariance (Suh 2010).

    ``U`` = mean of ``z z^T`` over the last ``EXTERNAL_ACCEL_WINDOW`` innovations; with
    ``U = sum lambda_i u_i u_i^T`` and ``mu_i = u_i^T (H P H^T + R) u_i``: no external
    acceleration while ``max(lambda_i - mu_i) < external_accel_gamma``, else
    ``R_ext = sum over lambda_i > mu_i of (lambda_i - mu_i) u_i u_i^T``.
    """
    x = st.x
    n = EXTERNAL_ACCEL_WINDOW
    x.innovations[x.n_innovations % n] = z
    x.n_innovations += 1
    x.external_accel = 0
    x.R_external = 0.0
    if x.n_innovations < n or not _finite(z):
        return r
    hist = x.innovations
    u = hist.T @ hist
    u /= n
    s0 = h @ x.P @ h.T + r
    lam, vec = np.linalg.eigh(u)
    mu = np.einsum('ij,ik,kj->j', vec, s0, vec)  # u_i^T S0 u_i
    excess = lam - mu
    if not excess.max() >= st.p.external_accel_gamma:
        _reached('adaptive: none')
        return r
    _reached('adaptive: external')
    pos = excess > 0.0
    v = vec[:, pos]
    x.R_external = (v * excess[pos]) @ v.T
    x.external_accel = 1
    x.external_accel_updates += 1
    return r + x.R_external


def filter_update_accel(st, y, r, gap_check=False):
    """Update tilt and accelerometer bias from one accelerometer sample.

    ``z = y - (C(q) g + b_a)``, ``H_a = [2 [(C g) x], 0, I]`` with ``g = g_z e_z`` (world).

    :param y: specific force, m/s^2, body (3,).
    :param r: its covariance R (3, 3), (m/s^2)^2.
    :param gap_check: True for the sample ending a bridged gap while ``gap_nis_threshold``
        is on: the NIS gate is not applied (nor its timer moved); the gap's consistency check
        on this NIS decides instead (``core_on_imu``).
    :returns: ``(accepted, reason, nis)``.
    """
    x, p, sw = st.x, st.p, st.sw
    if not x.initialized:
        return False, 'not_initialized', math.nan
    if not (_finite(y) and _finite(r)):
        return False, 'non_finite', math.nan
    dt = x.time - x.last_accel_time
    x.last_accel_time = x.time
    if sw.rest_detection:
        _rest_accel_window(st, y, dt)
        if x.at_rest and p.accel_rest_noise > 0.0:
            r = p.accel_rest_noise ** 2 * EYE3  # no external acceleration at rest
    if p.accel_lowpass_time_constant > 0.0:
        y = _lowpass_world(st, y, dt)
        if p.accel_external_gain > 0.0:  # the accelerometer's shaking adds to its noise
            r = r + (p.accel_external_gain ** 2 * x.accel_external_power) * EYE3
    # Before P is read: an opening gate resets the tilt's covariance.
    gate = 0.0 if gap_check else _accel_gate(st)
    g_body = dcm(x.q) @ np.array((0.0, 0.0, st.c.g_z))
    z = y - (g_body + x.accel_bias)
    h = np.zeros((3, 9))
    h[:, 0:3] = skew(2.0 * g_body)
    h[:, 6:9] = EYE3
    if sw.adaptive_external_accel:
        r = _adapt_external_accel(st, z, h, r)
    accepted, reason, nis = _correct(st, z, h, r, gate=gate)
    if reason == 'nis_gate':
        x.skipped_nis += 1
    if not gap_check:
        _accel_gate_after(st, gate, nis)
    return accepted, reason, nis


def _accel_gate(st):
    """Return the NIS gate of this accelerometer update: ``accel_nis_gate``, or 0 (open).

    Open when the NIS has stayed above the gate for ``accel_gate_timeout`` (> 0) of filter
    time: a lasting disagreement is taken as the attitude's, not as an outlier's. At the
    opening (the last update was gated) the tilt is taken as lost: it gets
    ``initial_attitude_sigma`` again (``set_tilt_sigma``), so that the disagreement moves the
    tilt and not the biases.
    """
    x, p = st.x, st.p
    gate, timeout = p.accel_nis_gate, p.accel_gate_timeout
    if gate > 0.0 and timeout > 0.0 and not math.isnan(x.accel_gated_since) and \
            x.time - x.accel_gated_since >= timeout:
        if x.last_accel_reason == R['accel_nis_gate']:
            set_tilt_sigma(st, p.initial_attitude_sigma)
        return 0.0
    return gate


def _accel_gate_after(st, gate, nis):
    """Note when the NIS went above ``accel_nis_gate`` (NaN again once one passes it).

    :param gate: the gate applied (0: open after the timeout; such an update is counted).
    :param nis: the update's NIS (NaN when ``S`` was singular: nothing changes).
    """
    x, p = st.x, st.p
    if not p.accel_nis_gate > 0.0 or math.isnan(nis):
        return
    if nis > p.accel_nis_gate:
        if math.isnan(x.accel_gated_since):
            x.accel_gated_since = x.time
        if gate == 0.0:
            x.accel_gate_timeouts += 1
    else:
        x.accel_gated_since = np.nan


def _mag_new_field(st, yn, dip, dt):
    """Apply VQF's rule for a new field: return True when the candidate became the reference.

    Called for a disturbed sample (an undisturbed one restarts the candidate: a candidate is
    the disturbing field, ``_mag_disturbance``). The candidate is a running mean of the
    strength and dip of the disturbed samples (``k = 1 - exp(-dt /
    mag_new_field_time_constant)``); a sample off it by more than ``mag_norm_tolerance`` (of
    the candidate's strength) or ``mag_dip_tolerance`` starts a new candidate. Its time grows
    by ``dt`` while ``|lp(gyro)| >= mag_new_field_min_rate``: a field fixed in the world keeps
    its strength and dip while the body turns, one that turns with the body (hard or soft
    iron on it) does not. The candidate is adopted once its time reaches
    ``mag_new_field_time``.

    :param yn: the sample's norm, T; ``dip``: its dip from the current tilt, rad.
    :param dt: s since the last gated sample.
    """
    x, p = st.x, st.p
    cn, cd = x.mag_candidate_strength, x.mag_candidate_dip
    if math.isnan(cn) or (p.mag_norm_tolerance > 0.0 and
                          abs(yn - cn) > p.mag_norm_tolerance * cn) or (
            p.mag_dip_tolerance > 0.0 and abs(dip - cd) > p.mag_dip_tolerance):
        _reached_mag('new field: candidate restarted')
        x.mag_candidate_strength, x.mag_candidate_dip, x.mag_candidate_time = yn, dip, 0.0
        return False
    lp = x.mag_lp_gyro
    if x.has_mag_lp_gyro and _dot3(lp, lp) >= p.mag_new_field_min_rate ** 2:
        _reached_mag('new field: rotating')
        x.mag_candidate_time += dt
    else:
        _reached_mag('new field: not rotating')
    k = 1.0 - math.exp(-dt / p.mag_new_field_time_constant)
    x.mag_candidate_strength = cn + k * (yn - cn)
    x.mag_candidate_dip = cd + k * (dip - cd)
    if x.mag_candidate_time < p.mag_new_field_time:
        return False
    _reached_mag('new field: adopted')
    x.mag_strength, x.mag_dip = x.mag_candidate_strength, x.mag_candidate_dip
    _mag_reference_update(st)
    x.mag_new_field_renewals += 1
    return True


def _grow_heading_variance(st, r3, var):
    """Add ``var / 4 v v^T`` to ``P_qq``: heading variance ``var`` about ``v = r3`` (rad^2)."""
    pm = st.x.P.copy()
    pm[0:3, 0:3] += (0.25 * var) * np.outer(r3, r3)
    st.x.P = pm


def _mag_disturbance(st, y, r3):
    """Return the factor of R for ``y``: 0 when it disagrees with the reference (skip it).

    Disturbed: its norm off the reference strength by more than ``mag_norm_tolerance`` of it,
    or its dip (from the tilt) off the reference dip by more than ``mag_dip_tolerance``. The
    new-field rule (``_mag_new_field``) may first renew the reference; the deprecated
    ``mag_disturbance_timeout`` adopts the sample after that long of disturbance. A rejected
    sample spends ``dt`` of the ``mag_max_rejection_time`` budget (an undisturbed one refills
    ``mag_rejection_factor dt``); with the budget spent a disturbed sample is used with R
    times ``mag_rejection_factor^2`` (VQF's reduced gain). A rejected sample adds
    ``mag_rejected_heading_noise^2 dt`` to the heading variance. An undisturbed sample is
    learned into a learned reference when ``mag_reference_time_constant > 0`` (running mean,
    then low-pass).
    """
    x, p = st.x, st.p
    yn = _norm3(y)
    if yn == 0.0:
        return 1.0
    dip = math.asin(min(1.0, max(-1.0, -_dot3(y, r3) / yn)))
    dt = 0.0 if math.isnan(x.last_mag_time) else x.time - x.last_mag_time
    disturbed = (p.mag_norm_tolerance > 0.0 and
                 abs(yn - x.mag_strength) > p.mag_norm_tolerance * x.mag_strength) or (
        p.mag_dip_tolerance > 0.0 and abs(dip - x.mag_dip) > p.mag_dip_tolerance)
    if p.mag_new_field_time > 0.0 and not disturbed:
        x.mag_candidate_strength, x.mag_candidate_dip, x.mag_candidate_time = yn, dip, 0.0
    elif p.mag_new_field_time > 0.0 and _mag_new_field(st, yn, dip, dt):
        x.mag_disturbed = 0
        x.mag_disturbed_since = np.nan
        x.last_mag_time = x.time
        return 1.0
    if not disturbed:
        _reached('mag: undisturbed')
        x.mag_disturbed = 0
        x.mag_disturbed_since = np.nan
        x.mag_rejection_time = max(0.0, x.mag_rejection_time - p.mag_rejection_factor * dt)
        tau = p.mag_reference_time_constant
        if tau > 0.0 and st.sw.learn_magnetic_reference:
            x.mag_reference_samples += 1
            n = x.mag_reference_samples
            a = max(1.0 / n, 1.0 - math.exp(-dt / tau))
            x.mag_strength += a * (yn - x.mag_strength)
            x.mag_dip += a * (dip - x.mag_dip)
            _mag_reference_update(st)
        x.last_mag_time = x.time
        return 1.0
    if math.isnan(x.mag_disturbed_since):
        x.mag_disturbed_since = x.time
    timeout = p.mag_disturbance_timeout
    if timeout > 0.0 and x.time - x.mag_disturbed_since >= timeout:
        _reached('mag: reference renewed')
        x.mag_strength, x.mag_dip = yn, dip
        _mag_reference_update(st)
        x.mag_reference_renewals += 1
        x.mag_reference_samples = 1
        x.mag_disturbed = 0
        x.mag_disturbed_since = np.nan
        return 1.0
    x.mag_disturbed = 1
    x.last_mag_time = x.time
    if p.mag_max_rejection_time > 0.0 and x.mag_rejection_time > p.mag_max_rejection_time:
        _reached_mag('rejection: reduced gain')
        x.mag_reduced_gain_updates += 1
        return p.mag_rejection_factor * p.mag_rejection_factor
    _reached('mag: disturbed')
    _reached_mag('rejection: rejected')
    x.mag_rejection_time += dt
    x.skipped_mag_disturbed += 1
    if p.mag_rejected_heading_noise > 0.0:
        _reached_mag('rejection: heading variance grown')
        _grow_heading_variance(st, r3, p.mag_rejected_heading_noise ** 2 * dt)
    return 0.0


def _correct_heading(st, z, c_m, r, r3):
    """Apply the magnetometer correction: heading only, biases untouched (Suh's 2nd stage).

    ``H = [2 [c x], 0, 0]`` with ``c = C(q) m``; ``S = H P H^T + R`` (singular: rejected);
    ``K = P H^T S^-1`` with its attitude rows projected, ``K_q <- r3 r3^T K_q``, and its bias
    rows zeroed; Joseph's form (valid for this gain) and the reset with ``K z``.

    :returns: ``(accepted, reason, nis)``.
    """
    h = np.zeros((3, 9))
    h[:, 0:3] = skew(2.0 * c_m)
    terms = _gain_terms(st.x.P, h, r, inverse_by_cofactors, ('mag S: invertible',
                                                             'mag S: singular'))
    if terms is None:
        return False, 'singular_innovation_covariance', math.nan
    pht, s_inv = terms
    k = pht @ s_inv  # K = P H^T S^-1, then projected: K_q <- r3 r3^T K_q, K_b <- 0
    k[0:3] = np.outer(r3, r3) @ k[0:3]
    k[3:9] = 0.0
    _apply_gain(st, k, h, r, z, learn=False)
    return True, 'ok', float(z @ s_inv @ z)


def filter_update_mag(st, y, r):
    """Update the heading from one magnetometer sample.

    The first sample after an initialisation without one sets the heading (TRIAD, tilt
    kept, ``heading_aligned``); later samples pass the norm/dip gate, then correct the heading.

    :param y: field, T, body (3,).
    :param r: its covariance R (3, 3), T^2.
    :returns: ``(accepted, reason, nis)``.
    """
    x, sw = st.x, st.sw
    if not x.initialized:
        return False, 'not_initialized', math.nan
    if not sw.use_mag:
        return False, 'mag_disabled', math.nan
    if not (_finite(y) and _finite(r)):
        return False, 'non_finite', math.nan
    r3 = dcm(x.q) @ st.c.up  # the world vertical in body axes
    if not x.heading_aligned:
        q = triad(st, r3, y)
        if q is None:
            _reached('heading: degenerate')
            return False, 'degenerate', math.nan
        _reached('heading: aligned')
        if q @ x.q < 0.0:
            q = -q  # keep the sign continuous
        x.q = q
        if sw.sign_flip:
            _flip_sign(x)
        x.heading_aligned = 1
        set_heading_sigma(st, st.p.initial_attitude_sigma)
        if math.isnan(x.mag_strength):
            _learn_mag_reference(st, r3, y)
        x.mag_reference_samples = 1
        return True, 'heading_aligned', math.nan
    if math.isnan(x.mag_ref[0]):
        # Heading set at the initialisation, reference not learned yet: learn it now.
        if _norm3(y) == 0.0:
            return False, 'degenerate', math.nan
        _learn_mag_reference(st, r3, y)
    scale = _mag_disturbance(st, y, r3) if st.c.mag_gating > 0.0 else 1.0
    c_m = dcm(x.q) @ x.mag_ref  # after the gate: it may have renewed the reference
    if scale == 0.0:
        return False, 'mag_disturbed', math.nan
    if scale != 1.0:
        r = r * scale  # the rejection budget is spent: used with a reduced gain
    return _correct_heading(st, y - c_m, c_m, r, r3)


# ----------------------------------------------------------------------------- input rules


def core_reset(st):
    """Put the set into a fresh ``EstimatorCore``'s state: filter reset, no stamps or counts."""
    st.x._rows[0][:] = 0.0
    st.x._rows[1][:] = 0
    filter_reset(st)
    st.x.pending_mag = np.nan
    st.x.last_dt = st.x.last_nis_accel = st.x.last_nis_mag = np.nan


def core_restart(st):
    """``EstimatorCore._restart``: the filter reset for a re-initialisation (jump, gap, ...)."""
    filter_reset(st)
    st.x.has_pending_mag = 0
    st.x.last_dt = np.nan


def _state_finite(x):
    q = x.q
    return math.isfinite(float(np.trace(x.P))) and math.isfinite(q[0] + q[1] + q[2] + q[3])


def _max_abs(v):
    return max(abs(v[0]), abs(v[1]), abs(v[2]))


def accel_skip_reason(st, gyro, accel, given):
    """Return why the accelerometer update of an IMU message is skipped, or None.

    In this order: not provided, saturated (``max_accel``), gyro saturated
    (``max_gyro_rate``), free fall (``|a| < free_fall_threshold``), off gravity
    (``||a| - gravity| > accel_rejection_threshold``).
    """
    sw = st.sw
    if not given:
        return 'accel_not_provided'
    if sw.max_accel > 0.0 and _max_abs(accel) >= sw.max_accel:
        return 'accel_saturated'
    if sw.max_gyro_rate > 0.0 and _max_abs(gyro) >= sw.max_gyro_rate:
        return 'gyro_saturated'
    norm = _norm3(accel)
    if norm < sw.free_fall_threshold:
        return 'accel_free_fall'
    thr = sw.accel_rejection_threshold
    if thr > 0.0 and abs(norm - st.p.gravity) > thr:
        return 'accel_off_gravity'
    return None


def _measurement_r(st, flags, cov, configured, invalid_reason, event):
    """Return the R of an update: the message's (``use_message_covariance``) or configured."""
    if st.sw.use_message_covariance:
        if flags & layout.FLAG_COV_INVALID:
            st.x.count(invalid_reason, event)
        elif flags & layout.FLAG_COV_GIVEN and cov is not None:
            return cov.reshape(3, 3)
    return configured * EYE3


def gap_covariance(st, dt):
    """Grow the attitude covariance for a bridged IMU gap of ``dt`` s (after its prediction).

    The step across the gap is predicted with the rate interpolated between the samples at
    its two ends (their mean, ``filter_predict``'s ``bridge``; the gyro and bias noises for
    ``dt``); the
    body rate's unmeasured departure from that rate, at most ``gap_rate_uncertainty``, adds
    an attitude error of std ``sigma = min(gap_rate_uncertainty dt, GAP_MAX_SIGMA)`` about
    each body axis: ``P_qq += (sigma / 2)^2 I`` (``q_e`` is half the rotation angle).
    """
    sigma = min(st.sw.gap_rate_uncertainty * dt, layout.GAP_MAX_SIGMA)
    pm = st.x.P.copy()
    pm[0:3, 0:3] += 0.25 * sigma * sigma * EYE3
    st.x.P = pm


def _core_initialize(st, t, gyro, accel, given, ev):
    """Initialise the filter from an IMU message (rule 1); return the outcome or None.

    None (``imu_no_tilt`` counted) when the message gives no tilt.
    """
    x, sw = st.x, st.sw
    if accel_skip_reason(st, gyro, accel, given) is not None:
        x.count('imu_no_tilt', ev)  # no tilt from it: wait for a usable sample
        return None
    mag = x.pending_mag.copy() if x.has_pending_mag and sw.use_mag else None
    if not filter_initialize(st, accel, mag):
        x.count('imu_no_tilt', ev)
        return None
    x.last_imu_ns, x.has_last_imu = t, 1
    return R['initialized']


def core_on_imu(st, t, v, flags, cov):
    """``EstimatorCore.on_imu`` for one set.

    A step longer than ``max_dt`` and at most ``max_gap`` is bridged (``gap_covariance``)
    and counted ``imu_gap_bridged``, unless the message's accelerometer NIS against the
    bridged prior exceeds ``gap_nis_threshold``: then the filter is re-initialised from it
    (``imu_gap_inconsistent``). That check takes the place of the NIS gate for this one
    update (the gate would count a re-initialising message twice). A longer step
    re-initialises it (``imu_gap``).

    :param t: header stamp, int ns.
    :param v: gyro rad/s then specific force m/s^2, body (6,).
    :param flags: ``layout.FLAG_*`` bits; ``cov``: (9,) the R to use, or None.
    :returns: ``(outcome, estimate)``: the last reason counted (else ``ok`` or
        ``initialized``) and True when the message yields an estimate.
    """
    x, sw = st.x, st.sw
    ev = _Event()
    gyro, accel = v[0:3], v[3:6]
    if not (_finite(gyro) and _finite(accel)):
        x.count('imu_nonfinite', ev)
        return ev.last, False
    if _max_abs(gyro) > PLAUSIBLE_GYRO or _max_abs(accel) > PLAUSIBLE_ACCEL:
        x.count('imu_implausible', ev)
        return ev.last, False
    if flags & layout.FLAG_NO_GYRO:
        x.count('imu_no_gyro', ev)
        return ev.last, False
    if t == 0:
        x.count('imu_zero_stamp', ev)
        return ev.last, False
    bridged = False
    if x.has_last_imu and x.initialized:
        dt_ns = t - x.last_imu_ns
        if dt_ns == 0:
            x.count('imu_duplicate_stamp', ev)
            return ev.last, False
        if dt_ns < 0:
            if float(-dt_ns) <= sw.time_jump_threshold * 1e9:
                x.count('imu_out_of_order', ev)
                return ev.last, False
            x.count('time_jump_back', ev)
            core_restart(st)
        elif float(dt_ns) > sw.max_dt * 1e9:
            if float(dt_ns) > sw.max_gap * 1e9:
                x.count('imu_gap', ev)
                core_restart(st)
            else:
                bridged = True
    given = not flags & layout.FLAG_NO_ACCEL
    if not x.initialized:
        outcome = _core_initialize(st, t, gyro, accel, given, ev)
        if outcome is None:
            return ev.last, False
    else:
        dt = float(t - x.last_imu_ns) * 1e-9
        x.last_dt = dt
        filter_predict(st, gyro, dt, bridged)
        if bridged:
            gap_covariance(st, dt)
        x.last_imu_ns = t
        skip = accel_skip_reason(st, gyro, accel, given)
        if skip is not None:
            x.count(skip, ev)
            x.last_nis_accel = np.nan
        else:
            r = _measurement_r(st, flags, cov, st.c.r_accel, 'accel_cov_invalid', ev)
            gap_check = bridged and sw.gap_nis_threshold > 0.0
            accepted, reason, nis = filter_update_accel(st, accel, r, gap_check)
            x.last_accel_reason = _ACCEL_REASON[reason]
            x.last_nis_accel = nis
            if not accepted:
                x.count(layout.REASONS[_ACCEL_REASON[reason]], ev)
        outcome = R['ok']
        if bridged:
            nis = x.last_nis_accel  # NaN: no accelerometer update to check the prior with
            if sw.gap_nis_threshold > 0.0 and nis > sw.gap_nis_threshold:
                _reached('gap: inconsistent')
                x.count('imu_gap_inconsistent', ev)
                core_restart(st)
                outcome = _core_initialize(st, t, gyro, accel, given, ev)
                if outcome is None:
                    return ev.last, False
            else:
                _reached('gap: bridged')
                x.count('imu_gap_bridged', ev)
    if not _state_finite(x):
        x.count('filter_nonfinite', ev)
        core_restart(st)
        return ev.last, False
    x.imu_count += 1
    return (ev.last if ev.last >= 0 else outcome), True


def mag_calibration_on(b, s):
    """Return True unless the calibration is the default (``b`` zero and ``s`` identity)."""
    return bool(np.any(b != 0.0) or np.any(s != EYE3))


def calibrate_mag(sw, m, cov):
    """Return the calibrated field ``S (m - b)`` and covariance ``S C S^T`` (``cov`` or None).

    Sums are written out left to right, as the kernel's (``mag_calibrate``).

    :param sw: the run (``mag_hard_iron`` b (3,) T, ``mag_soft_iron`` S (3, 3)).
    :param m: raw field, T, sensor axes (3,).
    :param cov: (9,) row-major message covariance, T^2, or None.
    """
    b, s = sw.mag_hard_iron, sw.mag_soft_iron
    d = [float(m[0]) - b[0], float(m[1]) - b[1], float(m[2]) - b[2]]
    out = np.array([_dot3(s[i], d) for i in range(3)])
    if cov is None:
        return out, None
    c = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    sc = [[_dot3(s[i], c[:, j]) for j in range(3)] for i in range(3)]
    return out, np.array([[_dot3(sc[i], s[j]) for j in range(3)] for i in range(3)]).reshape(9)


# The online hard-iron estimate (``mag_online_hard_iron_time_constant`` > 0) learns only
# samples within this factor of the fit's RMS radius about the applied offset: a sample of a
# sphere of radius r about b lies within |b| + r <= sqrt(2 (|b|^2 + r^2)) of the origin, so no
# sphere sample is refused even before any offset is applied; a spike of several fields is.
IRON_OUTLIER_FACTOR = 2.0


def _iron_learn(x, m, y, lam):
    """Add the sample ``m`` (``y = |m|^2``) to the exponentially weighted moments.

    With ``W <- lam W + 1``, ``a = 1 / W``, ``d = m - mean``, ``e = y - mean_square``
    (West 1979, weighted incremental moments): ``mean += a d``, ``mean_square += a e``,
    ``Cov <- (1 - a) (Cov + a d d^T)``, ``cross <- (1 - a) (cross + a d e)``,
    ``var_y <- (1 - a) (var_y + a e^2)``.
    """
    w = lam * x.mag_iron_weight + 1.0
    a = 1.0 / w
    mean = x.mag_iron_mean
    d = [float(m[0]) - mean[0], float(m[1]) - mean[1], float(m[2]) - mean[2]]
    e = y - x.mag_iron_mean_square
    x.mag_iron_weight = w
    x.mag_iron_mean = [mean[i] + a * d[i] for i in range(3)]
    x.mag_iron_mean_square = x.mag_iron_mean_square + a * e
    c = x.mag_iron_covariance.copy()
    for i in range(3):
        for j in range(i, 3):
            c[i, j] = c[j, i] = (1.0 - a) * (c[i, j] + a * d[i] * d[j])
    x.mag_iron_covariance = c
    cr = x.mag_iron_cross
    x.mag_iron_cross = [(1.0 - a) * (cr[i] + a * d[i] * e) for i in range(3)]
    x.mag_iron_square_variance = (1.0 - a) * (x.mag_iron_square_variance + a * e * e)


def _iron_radius_square(x, b):
    """Return the weighted mean of ``|m - b|^2``: ``mean_square - 2 mean . b + b . b``."""
    return x.mag_iron_mean_square - 2.0 * _dot3(x.mag_iron_mean, b) + _dot3(b, b)


def _iron_solve(st):
    """Return the offset of the sphere fit when it is observed and significant, else the old.

    The sphere ``|m - b|^2 = r^2`` is linear in ``b`` and ``c = r^2 - |b|^2``:
    ``|m|^2 = 2 m . b + c``. Eliminating ``c`` (its least-squares value is
    ``mean_square - 2 mean . b``) leaves ``2 Cov b = cross`` (Cov: the samples' covariance,
    cross: their covariance with ``|m|^2``). Along an eigenvector ``v`` of ``Cov``
    (eigenvalue ``l``, the samples' variance along ``v``) ``b . v = v . cross / (2 l)``.
    A direction is observed when ``l >= (min_spread r)^2`` (``r^2`` the mean
    ``|m - b_old|^2``); the fit is used only when all three are (a family of spheres fits
    samples of fewer, e.g. a ring of turns about one axis). The fit's norm residual
    ``e = sqrt(res) / (2 r)`` (``res = var_y - sum (v . cross)^2 / l``, the variance of
    ``|m|^2`` the fit leaves) moves ``b`` along ``v`` by at most ``r e / sqrt(l) =
    sqrt(res) / (2 sqrt(l))`` whatever its correlation (Cauchy-Schwarz): ``B`` with the
    smallest ``l``. The fit replaces ``b_old`` only when it differs from it by more than ``2 B``
    (then it is the closer of the two if its residual is its error). An error the fit absorbs
    into ``b`` leaves no residual: a field fixed in the world that changed inside the window
    (README "Online hard-iron estimate") is not caught by it.

    :returns: ``(b, observed)``: the offset (3,) T (``b_old`` when kept) and the number of
        observed directions.
    """
    x, p = st.x, st.p
    b_old = x.mag_iron_offset.copy()
    r2 = _iron_radius_square(x, b_old)
    if not r2 > 0.0:
        return b_old, 0
    lam, vec = np.linalg.eigh(x.mag_iron_covariance)
    bound = p.mag_online_hard_iron_min_spread * p.mag_online_hard_iron_min_spread * r2
    cross_ = x.mag_iron_cross
    b = b_old.copy()
    explained = 0.0
    observed = 0
    lam_min = 0.0
    for k in range(3):
        if lam[k] >= bound and lam[k] > 0.0:
            v = vec[:, k]
            along = _dot3(v, cross_)
            b = b + (along / (2.0 * lam[k]) - _dot3(v, b_old)) * v
            explained += along * along / lam[k]
            if observed == 0:
                lam_min = lam[k]  # ascending: the first observed is the smallest
            observed += 1
    residual = max(0.0, x.mag_iron_square_variance - explained)
    moved = b - b_old
    if observed < 3 or not _dot3(moved, moved) * lam_min > residual:
        return b_old, observed
    x.mag_iron_updates += 1
    return b, observed


def _iron_realign(st, b):
    """Realign the heading and relearn the reference after the offset moved to ``b``.

    The heading set (TRIAD) and the reference learned from samples with another offset are
    off by the change: the next sample sets the heading again (``heading_aligned`` cleared)
    and, with ``learn_magnetic_reference``, the reference strength and dip again.
    """
    x = st.x
    x.mag_iron_reference_offset = b
    if not (x.initialized and st.sw.use_mag):
        return
    x.mag_iron_realignments += 1
    x.heading_aligned = 0
    if st.sw.learn_magnetic_reference:
        x.mag_strength = x.mag_dip = np.nan
        _mag_reference_update(st)
    x.mag_candidate_strength = x.mag_candidate_dip = np.nan
    x.mag_candidate_time = 0.0
    x.mag_disturbed = 0
    x.mag_disturbed_since = np.nan


def _iron_heading_variance(st, step):
    """Grow the heading std by what the offset's change ``step`` (3,) T can turn it.

    A change ``step`` of the subtracted offset turns the field's horizontal part (the
    reference's, ``h = strength cos(dip)``) by at most ``delta = |step| / h`` rad: the heading
    std ``sigma`` (``sigma^2 = 4 r3^T P_qq r3``) becomes ``sigma + delta`` (errors add in the
    worst case), i.e. the heading variance grows by ``2 sigma delta + delta^2``.
    """
    x = st.x
    if not (x.initialized and x.heading_aligned and st.sw.use_mag) or \
            math.isnan(x.mag_strength):
        return
    h = x.mag_strength * math.cos(x.mag_dip)
    moved = _dot3(step, step)
    if not (h > 0.0 and moved > 0.0):
        return
    delta = math.sqrt(moved) / h
    r3 = dcm(x.q) @ st.c.up
    sigma = math.sqrt(max(0.0, 4.0 * _dot3(r3, x.P[0:3, 0:3] @ r3)))
    _grow_heading_variance(st, r3, 2.0 * sigma * delta + delta * delta)


def online_hard_iron(st, t, m):
    """Learn the sample into the online hard-iron fit; return ``m - b`` (the applied offset).

    ``m`` (3,) T, sensor axes, after the static calibration; ``t`` its stamp, int ns. The
    moments forget with ``exp(-dt / mag_online_hard_iron_time_constant)`` (``dt``: s since
    the last learned sample). A sample farther than ``IRON_OUTLIER_FACTOR`` times the fit's RMS
    radius from the applied offset is not learned (counted). After each learned sample the
    offset is solved (``_iron_solve``); when it moved by more than ``mag_norm_tolerance`` of
    the field from the one the heading was aligned with, the heading is realigned
    (``_iron_realign``).
    """
    x, p = st.x, st.p
    b = x.mag_iron_offset.copy()
    y = _dot3(m, m)
    d = np.array([float(m[0]) - b[0], float(m[1]) - b[1], float(m[2]) - b[2]])
    if x.mag_iron_weight > 0.0:
        r2 = _iron_radius_square(x, b)
        if _dot3(d, d) > IRON_OUTLIER_FACTOR * IRON_OUTLIER_FACTOR * r2:
            x.mag_iron_outliers += 1
            return d
        dt = max(0.0, float(t - x.mag_iron_last_ns) * 1e-9)
        lam = math.exp(-dt / p.mag_online_hard_iron_time_constant)
    else:
        lam = 0.0
    _iron_learn(x, m, y, lam)
    x.mag_iron_last_ns = t
    x.mag_iron_samples += 1
    b_new, x.mag_iron_observed = _iron_solve(st)
    x.mag_iron_offset = b_new
    _iron_heading_variance(st, b_new - b)
    r2 = _iron_radius_square(x, b_new)
    tol = p.mag_norm_tolerance
    moved = b_new - x.mag_iron_reference_offset
    if tol > 0.0 and _dot3(moved, moved) > tol * tol * r2:
        _iron_realign(st, b_new)
    return np.array([float(m[0]) - b_new[0], float(m[1]) - b_new[1], float(m[2]) - b_new[2]])


def core_on_mag(st, t, v, flags, cov):
    """``EstimatorCore.on_mag`` for one set; return the outcome (as ``core_on_imu``).

    :param t: header stamp, int ns.
    :param v: raw field in T, sensor (body) axes, in ``v[0:3]``; calibrated by the run's
        ``mag_hard_iron`` / ``mag_soft_iron`` after the rules that judge the raw message.
    """
    x, sw = st.x, st.sw
    ev = _Event()
    m = v[0:3]
    if not _finite(m):
        x.count('mag_nonfinite', ev)
        return ev.last
    if _max_abs(m) > PLAUSIBLE_MAG:
        x.count('mag_implausible', ev)
        return ev.last
    if t == 0:
        x.count('mag_zero_stamp', ev)
        return ev.last
    if x.initialized and x.has_last_imu and float(x.last_imu_ns - t) > sw.mag_max_lag * 1e9:
        x.count('mag_stale', ev)
        return ev.last
    x.mag_count += 1
    if sw.mag_calibrated:
        m, cov = calibrate_mag(sw, m, cov if flags & layout.FLAG_COV_GIVEN else None)
    if st.p.mag_online_hard_iron_time_constant > 0.0:
        m = online_hard_iron(st, t, m)
    if not x.initialized:
        x.pending_mag, x.has_pending_mag = m, 1  # kept for the initialisation
        return R['mag_pending']
    if not sw.use_mag:
        return R['mag_disabled']
    r = _measurement_r(st, flags, cov, st.c.r_mag, 'mag_cov_invalid', ev)
    accepted, reason, nis = filter_update_mag(st, m, r)
    code = _MAG_REASON[reason]
    x.last_mag_reason = code
    x.last_nis_mag = nis
    if not accepted:
        x.count(layout.REASONS[code], ev)
    if not _state_finite(x):
        x.count('filter_nonfinite', ev)
        core_restart(st)
    return ev.last if ev.last >= 0 else code


# ----------------------------------------------------------------------------- record


def published_scale(p):
    """Return ``d d^T`` (3, 3) of the published covariance's factors, or None when both are 1.

    ``d = (sqrt(t), sqrt(t), sqrt(h))`` with ``t = published_tilt_variance_scale`` and ``h =
    published_heading_variance_scale`` (world axes: z is vertical in ENU, NED and NWU).

    :param p: the set's params (``_Row``, or ``FilterSettings``: the same names).
    """
    t, h = p.published_tilt_variance_scale, p.published_heading_variance_scale
    if t == 1.0 and h == 1.0:
        return None
    d = np.array((math.sqrt(t), math.sqrt(t), math.sqrt(h)))
    return np.outer(d, d)


def consider_terms(cm, v, p, cov):
    """Return the published covariance ``cov`` plus its consider terms (issue 17).

    ``sigma^2 C^T (4 V_q V_q^T) C`` (world axes), ``sigma = published_gyro_scale_sigma``,
    ``V_q`` the half-angle rows of the sensitivity to the gyro scale errors (a scale error
    nothing estimates turns the attitude by ``V s``); ``(published_accel_bias_sigma /
    gravity)^2`` on the two horizontal world axes (an unestimated accelerometer bias tilts the
    estimate by its horizontal part over g; world z is vertical in ENU, NED and NWU); ``cov``
    itself when both are 0.

    :param cm: ``C(q)`` of the attitude (3, 3), world to body; ``v``: the sensitivity ``V``
        (9, 3).
    :param p: the set's params; ``cov``: (3, 3) rad^2, world axes.
    """
    sig, sb = p.published_gyro_scale_sigma, p.published_accel_bias_sigma
    if sig > 0.0:
        w = cm.T @ v[0:3]
        cov = cov + (4.0 * sig * sig) * (w @ w.T)
    if sb > 0.0:
        tilt = (sb / p.gravity) ** 2
        cov = cov + np.diag((tilt, tilt, 0.0))
    return cov


def published_covariance(cm, p_qe, v, p):
    """Return the published orientation covariance, rad^2, world axes (3, 3).

    ``C^T (4 P_qe) C`` (``dtheta_body = 2 q_e``) element by element times ``published_scale``
    (issue 17: the tilt and heading factors; the filter's P is not changed), plus
    ``consider_terms``.

    :param cm: ``C(q)`` of the attitude (3, 3), world to body.
    :param p_qe: the attitude block of ``P`` (3, 3); ``v``: the sensitivity ``V`` (9, 3).
    :param p: the set's params (``_Row``, or ``FilterSettings``: the same names).
    """
    cov = cm.T @ (4.0 * p_qe) @ cm
    scale = published_scale(p)
    return consider_terms(cm, v, p, cov if scale is None else cov * scale)


def write_record(x, out, mode, p):
    """Write the estimate of set state ``x`` into ``out`` (``layout.RECORD`` or ``RECORD_Q``).

    ``orientation_covariance``: ``published_covariance`` (rad^2, world axes),
    ``attitude_sigma = 2 sqrt(diag P_qe)`` (the filter's own).

    :param p: the set's params (``_Row``): the published factors.
    """
    if mode == 1:
        out[:] = x.q
        return
    rec = layout.View(layout.RECORD, out.reshape(1, -1))
    pm = x.P
    cm = dcm(x.q)
    rec.q = x.q
    rec.orientation_covariance = published_covariance(cm, pm[0:3, 0:3],
                                                      x.gyro_scale_sensitivity, p)
    rec.attitude_sigma = 2.0 * np.sqrt(np.diag(pm)[0:3])
    rec.trace_P = np.trace(pm)
    rec.gyro_bias = x.gyro_bias
    rec.accel_bias = x.accel_bias
    rec.nis_accel = x.last_nis_accel


# ----------------------------------------------------------------------------- entry points


def _sets(switches, rules, params, coeffs, state_f, state_i):
    params = np.asarray(params, dtype=np.float64)
    m = params.shape[0] if params.ndim == 2 else 0
    if params.shape != (m, layout.PARAMS.size) or m < 1:
        raise ValueError(f'params must be (M, {layout.PARAMS.size}) with M >= 1, '
                         f'got {params.shape}')
    for name, a, block in (('coeffs', coeffs, layout.COEFFS), ('state_f', state_f,
                           layout.STATE_F), ('state_i', state_i, layout.STATE_I)):
        if not isinstance(a, np.ndarray) or a.shape != (m, block.size) or \
                a.dtype != block.dtype:
            raise ValueError(f'{name} must be an ({m}, {block.size}) {block.dtype} array')
    if not (state_f.flags.writeable and state_i.flags.writeable):
        raise ValueError('state_f and state_i must be writeable (updated in place)')
    run = _run(np.asarray(switches, dtype=np.int64).tobytes(),
               np.asarray(rules, dtype=np.float64).tobytes())
    return [_Set(run, params[k], coeffs[k], state_f[k], state_i[k]) for k in range(m)]


def reset(switches, rules, params, coeffs, state_f, state_i):
    """Put every set into a fresh ``EstimatorCore``'s state, in place (as the kernel's).

    :param switches: (NS,) int64 ``layout.SWITCHES``.
    :param rules: (NR,) float64 ``layout.RULES``.
    :param params: (M, NP) float64 ``layout.PARAMS``.
    :param coeffs: (M, NC) float64 ``layout.coefficients(params, switches)``.
    :param state_f: (M, NF) float64 ``layout.STATE_F``, written.
    :param state_i: (M, NI) int64 ``layout.STATE_I``, written.
    """
    for st in _sets(switches, rules, params, coeffs, state_f, state_i):
        core_reset(st)


def run_events(switches, rules, params, coeffs, state_f, state_i, kinds, stamps, values,
               flags, covs, reasons, record_index, record, record_mode):
    """Run events through every set with ``EstimatorCore``'s rules, in place (as the kernel's).

    :param switches: rules, params, coeffs, state_f, state_i: as ``reset``.
    :param kinds: (N,) int8 ``layout.IMU`` / ``layout.MAG``.
    :param stamps: (N,) int64 header stamps, ns.
    :param values: (N, 6) float64: IMU gyro rad/s and specific force m/s^2, body; MAG the field,
        T, body, in columns 0..2.
    :param flags: (N,) int32 ``layout.FLAG_*`` bits.
    :param covs: (N, 9) float64 the R to use where ``FLAG_COV_GIVEN`` (row-major), or None.
    :param reasons: (N, M) int16 written with each event's outcome per set (the last reason
        counted, else ``ok``, ``initialized``, ``heading_aligned``, ``mag_pending`` or
        ``mag_disabled``), or None.
    :param record_index: (N,) int64 the record row of each IMU event (-1: none), or None.
    :param record: (R, M, NREC) float64 written where ``record_index >= 0``: the estimate,
        NaN where the set's event yielded none; or None.
    :param record_mode: 0 for ``layout.RECORD`` columns, 1 for ``layout.RECORD_Q``.
    """
    sets = _sets(switches, rules, params, coeffs, state_f, state_i)
    kinds = np.asarray(kinds)
    n = kinds.shape[0]
    stamps = np.asarray(stamps, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64)
    flags = np.asarray(flags, dtype=np.int32)
    if stamps.shape != (n,) or values.shape != (n, 6) or flags.shape != (n,) or \
            (covs is not None and np.shape(covs) != (n, 9)):
        raise ValueError('kinds (N,), stamps (N,), values (N, 6), flags (N,), covs (N, 9)')
    if reasons is not None and np.shape(reasons) != (n, len(sets)):
        raise ValueError(f'reasons must be ({n}, {len(sets)})')
    if record is not None and record_index is None:
        raise ValueError('record needs record_index')
    stamps_l = stamps.tolist()
    kinds_l = kinds.tolist()
    flags_l = flags.tolist()
    for k, st in enumerate(sets):
        for e in range(n):
            cov = None if covs is None else covs[e]
            if kinds_l[e] == layout.IMU:
                outcome, estimate = core_on_imu(st, stamps_l[e], values[e], flags_l[e], cov)
                if record is not None and record_index[e] >= 0:
                    out = record[record_index[e], k]
                    if estimate:
                        write_record(st.x, out, record_mode, st.p)
                    else:
                        out[:] = np.nan
            else:
                outcome = core_on_mag(st, stamps_l[e], values[e], flags_l[e], cov)
            if reasons is not None:
                reasons[e, k] = outcome
