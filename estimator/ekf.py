"""Quaternion indirect (error-state) Kalman filter for attitude, numpy only.

The filter of the seed note (``/work/shared/docs/seed-notes.md`` section 2), after Suh 2010.

State. The nominal attitude ``q_hat = [e1, e2, e3, eta]`` (``C(q_hat)`` maps world to body
coordinates), the gyro bias estimate ``b_g`` (rad/s, body) and the accelerometer bias
estimate ``b_a`` (m/s^2, body). The 9 error state is ``x = [q_e, b_g, b_a]``: ``q_e`` is the
vector part of the small error quaternion with truth ``q = q_hat (x) [q_e, 1]`` (error on the
body side, ``dtheta_body = 2 q_e``); ``P`` (9, 9) is the covariance of
``[q_e, b_g - b_g_hat, b_a - b_a_hat]``.

Bias feedback. In Suh's indirect filter ``q_hat`` is propagated with the raw gyro ``y_g`` and
the bias estimate stays in the state, where it drives ``q_e`` through
``A = [[-[y_g x], -0.5 I, 0], 0, 0]`` and so reaches ``q_hat`` at the next reset. Here the
same feedback is applied directly: ``q_hat`` is propagated with the bias-corrected rate
``w_hat = y_g - b_g_hat`` and ``q_e`` stays zero between updates. To first order in ``dt``
both are the same filter; this one also stays right when several predictions come between two
updates and needs no reset after ``predict``. Consequently the ``skew`` block of ``A`` is
``-[w_hat x]``, Suh's ``-[y_g x]`` for a nominal that carries the bias correction (the two
differ by ``|b_g| dt``, i.e. 4e-4 rad per step for the note's bias at 50 Hz);
``a_matrix_block: zero`` replaces it by 0 (the note's proposal).

Nominal integration. A ``predict`` step ends at its gyro sample. ``integrator: exact`` holds
one rate over the step and applies the exponential map: by default (``gyro_step_rate: mean``)
the mean of the previous and the current sample, which is right to second order for the
interval between them (on the seed scenario with finely integrated truth it halves the error
of holding the latest sample: raw RMSE 0.0016 against 0.0030); ``suh3`` is Suh's third-order
step with the current and previous samples, the association the reference used.

Transition matrix. ``F = expm(A dt)`` in closed form for ``A`` held over the step:
``F11 = exp(-[w x] dt)`` (Rodrigues), ``F12 = -0.5 int_0^dt exp(-[w x] s) ds`` (exact, with
series for small ``|w| dt``), identity for the biases. With ``zero``: ``F11 = I``,
``F12 = -0.5 dt I``.

Process noise. ``w = [-0.5 n_g, n_bg, n_ba]``, ``Q_c = diag(0.25 gyro_noise^2,
gyro_bias_noise^2, accel_bias_noise^2)`` (per axis). ``continuous`` (default):
``Q_d = int_0^dt F(s) G Q_c G^T F(s)^T ds`` with the rotation of ``F`` neglected in the
(tiny) bias terms: ``Q11 = (0.25 gyro_noise^2 dt + gyro_bias_noise^2 dt^3 / 12) I`` (the gyro
term is exact, isotropic noise is rotation invariant), ``Q12 = -gyro_bias_noise^2 dt^2 / 4 I``,
``Q22 = gyro_bias_noise^2 dt I``, ``Q33 = accel_bias_noise^2 dt I``. ``per_step``: ``Q =
diag(0.25 gyro_noise^2, gyro_bias_noise^2, accel_bias_noise^2)`` every step whatever ``dt``,
as the note's reference code did.

Updates. Accelerometer (tilt and accelerometer bias): ``y_a = C(q) g + b_a + n``, ``g`` the
world gravity-reaction vector (``+gravity`` along the world's up: ``[0, 0, g]`` in ENU and
NWU, ``[0, 0, -g]`` in NED), ``H_a = [2 [(C(q_hat) g) x], 0, I]``; the innovation is
``y_a - C(q_hat) g - b_a_hat`` (``z_a - H_a x`` with ``x = [0, b_g_hat, b_a_hat]``).
Magnetometer (heading only): ``y_m = C(q) m + n``, ``H_m = [2 [(C(q_hat) m) x], 0, 0]``; the
gain's attitude rows are projected with ``r3 r3^T``, ``r3 = C(q_hat) e_up`` (the world vertical
in body axes), and its bias rows are zeroed (Suh's second-stage gain), so the magnetometer can
only turn the estimate about the vertical and never moves the biases. Both updates use Joseph's
form ``P = (I - K H) P (I - K H)^T + K R K^T``, which holds for any gain (also the projected
one), then symmetrise ``P``, then reset (``_apply_error``): ``q_hat <- normalise(q_hat (x)
[q_e, 1])``, ``q_e = 0``, biases ``+=`` their corrections, in the same call (no step of delay).
The reset's covariance Jacobian (``I - [q_e x]``, second order) is neglected, as in Suh.

Magnetic reference ``m`` (world frame). Its horizontal part points to magnetic north: true north
(ENU ``+y``, NED ``+x``, NWU ``+x``) turned about the vertical towards east by
``magnetic_declination`` (east positive, so a positive declination means magnetic north is east
of true north and the heading estimate is relative to true north). Its dip is positive below
the horizon. With ``learn_magnetic_reference`` the strength and dip come from the first
magnetometer sample used (``|y_m|`` and the angle of ``y_m`` to the horizontal plane of the
current estimate), otherwise from ``magnetic_field_strength`` and ``magnetic_dip``. The first
magnetometer sample after ``initialize`` (when ``initialize`` got none) sets the heading exactly
(TRIAD, tilt kept) instead of filtering it.
"""

from collections.abc import Mapping
import math

import numpy as np

from estimator import quaternion as quat
from estimator.settings import FilterSettings

# World frames: (up, true north, east) unit vectors in world coordinates.
_FRAME_AXES = {
    'enu': ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),
    'ned': ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    'nwu': ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
}

# The horizontal part of a vector used for heading must be at least this fraction of its norm.
_MIN_HORIZONTAL_FRACTION = 1e-3

# Below this |w| dt the closed-form F uses its Taylor series (relative truncation < 1e-18).
_SMALL_ANGLE = 1e-2

# Number of accelerometer innovations in Suh's adaptive external-acceleration estimate.
_EXTERNAL_ACCEL_WINDOW = 3

_NAN3 = np.full(3, np.nan)
_NAN33 = np.full((3, 3), np.nan)


class UpdateResult:
    """Outcome of one measurement update (read-only attributes).

    :param innovation: measurement minus prediction, shape (3,), body axes, unit of the
        measurement (m/s^2 or T); NaN when nothing was computed.
    :param S: innovation covariance, shape (3, 3), unit squared; NaN when not computed.
    :param nis: normalised innovation squared ``innovation^T S^-1 innovation``; NaN when not
        computed (also for the heading alignment).
    :param accepted: True when the measurement changed the state.
    :param reason: ``ok``, ``heading_aligned``, ``not_initialized``, ``mag_disabled``,
        ``non_finite`` (NaN or inf in the measurement or its covariance), ``degenerate`` (zero
        vector, or a field without horizontal part) or ``singular_innovation_covariance``.
    """

    __slots__ = ('_innovation', '_S', '_nis', '_accepted', '_reason')

    def __init__(self, innovation, S, nis, accepted, reason):  # noqa: N803 (the field name)
        self._innovation = innovation
        self._S = S
        self._nis = nis
        self._accepted = accepted
        self._reason = reason

    innovation = property(lambda self: self._innovation, doc='Measurement minus prediction.')
    S = property(lambda self: self._S, doc='Innovation covariance (3, 3).')
    nis = property(lambda self: self._nis, doc='Normalised innovation squared.')
    accepted = property(lambda self: self._accepted, doc='True when the state changed.')
    reason = property(lambda self: self._reason, doc='Why (``ok`` when accepted).')

    def __repr__(self):
        return (f'UpdateResult(innovation={self._innovation!r}, S={self._S!r}, '
                f'nis={self._nis!r}, accepted={self._accepted!r}, reason={self._reason!r})')


def _rejected(reason, innovation=_NAN3, s=_NAN33):
    return UpdateResult(innovation.copy(), s.copy(), float('nan'), False, reason)


def _dcm(q):
    """Return ``C(q)`` (eq. 6.15) of a unit quaternion, without validation (hot path)."""
    e1, e2, e3, eta = q
    e11, e22, e33 = e1 * e1, e2 * e2, e3 * e3
    e12, e13, e23 = e1 * e2, e1 * e3, e2 * e3
    n1, n2, n3 = eta * e1, eta * e2, eta * e3
    return np.array([
        [1.0 - 2.0 * (e22 + e33), 2.0 * (e12 + n3), 2.0 * (e13 - n2)],
        [2.0 * (e12 - n3), 1.0 - 2.0 * (e33 + e11), 2.0 * (e23 + n1)],
        [2.0 * (e13 + n2), 2.0 * (e23 - n1), 1.0 - 2.0 * (e11 + e22)],
    ])


def _skew_into(out, p, scale=1.0):
    """Write ``scale [p x]`` into the 3x3 view ``out`` (diagonal set to zero)."""
    x, y, z = scale * p[0], scale * p[1], scale * p[2]
    out[0, 0] = 0.0
    out[0, 1] = -z
    out[0, 2] = y
    out[1, 0] = z
    out[1, 1] = 0.0
    out[1, 2] = -x
    out[2, 0] = -y
    out[2, 1] = x
    out[2, 2] = 0.0


def _skew_items(h, x, y, z):
    """Write ``[p x]`` of ``p = (x, y, z)`` into the first three columns of ``h`` (3, 9).

    Only the six off-diagonal items are written (the diagonal stays zero).
    """
    h[0, 1] = -z
    h[0, 2] = y
    h[1, 0] = z
    h[1, 2] = -x
    h[2, 0] = -y
    h[2, 1] = x


def _qmul(a, b):
    """Return ``a (x) b`` (Hamilton, ``[e, eta]`` order), without validation (hot path)."""
    a1, a2, a3, a0 = a
    b1, b2, b3, b0 = b
    return np.array([
        a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2,
        a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3,
        a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1,
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
    ])


def _exact_step(e1, e2, e3, eta, w0, w1, w2, dt):
    """Return ``normalise(q (x) exp_increment(w, dt))`` as a tuple, from floats (hot path)."""
    rate = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    half = 0.5 * rate * dt
    if half < 1e-4:
        sinc = 0.5 * dt * (1.0 - half * half / 6.0)
    else:
        sinc = math.sin(half) / rate
    b1, b2, b3, b0 = w0 * sinc, w1 * sinc, w2 * sinc, math.cos(half)
    x = eta * b1 + b0 * e1 + e2 * b3 - e3 * b2
    y = eta * b2 + b0 * e2 + e3 * b1 - e1 * b3
    z = eta * b3 + b0 * e3 + e1 * b2 - e2 * b1
    w = eta * b0 - e1 * b1 - e2 * b2 - e3 * b3
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def _finite(a):
    """Return True when every element of the small array ``a`` is finite (hot path)."""
    return all(map(math.isfinite, a.flat))


def _inv_spd3(s):
    """Return the inverse of the symmetric 3x3 matrix ``s`` (cofactors), or None if singular."""
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e = s[1, 1], s[1, 2]
    f = s[2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if not (det > 0.0 and math.isfinite(det)):
        return None
    inv = np.array([
        [c00, c01, c02],
        [c01, a * f - c * c, b * c - a * e],
        [c02, b * c - a * e, a * d - b * b],
    ])
    inv /= det
    return inv


def _suh3_step(q, w, w_prev, dt):
    """Return Suh's third-order step (``quaternion.suh_third_order_step``) as one product.

    ``M q = q (x) p`` because ``Omega(w) q = q (x) [w, 0]`` and
    ``Omega(w_prev) Omega(w) q = q (x) [w, 0] (x) [w_prev, 0]``; so
    ``p = [(3/4 T - |w|^2 T^3 / 48) w - 1/4 T w_prev - T^2 / 24 (w x w_prev),
    1 - |w|^2 T^2 / 6 + T^2 / 24 (w . w_prev)]``, then normalise.
    """
    w2 = float(w @ w)
    t2 = dt * dt
    a = 0.75 * dt - w2 * t2 * dt / 48.0
    b = 0.25 * dt
    c = t2 / 24.0
    x = np.cross(w, w_prev)
    vec = a * w - b * w_prev - c * x
    p = (vec[0], vec[1], vec[2], 1.0 - w2 * t2 / 6.0 + c * float(w @ w_prev))
    out = _qmul(q, p)
    out /= math.sqrt(out @ out)
    return out


def _vector3(value, name):
    """Return ``value`` as a float array of shape (3,), or raise ValueError on a wrong shape."""
    a = np.asarray(value, dtype=float)
    if a.shape != (3,):
        raise ValueError(f'{name} must have shape (3,), got {a.shape}')
    return a


class AttitudeEKF:
    """Quaternion indirect Kalman filter (seed note section 2); see the module docstring.

    :param settings: filter settings; ``FilterSettings()`` when None.
    """

    def __init__(self, settings=None):
        if settings is None:
            settings = FilterSettings()
        if not isinstance(settings, FilterSettings):
            raise ValueError(f'settings must be a FilterSettings, got {type(settings).__name__}')
        self._settings = settings
        self._eye3 = np.eye(3)
        self._eye9 = np.eye(9)
        self._F = np.eye(9)
        self._F_top = self._F[0:3, 0:6]
        self._Q = np.zeros((9, 9))
        self._H = np.zeros((3, 9))
        self._H_accel = np.zeros((3, 9))
        self._H_accel[:, 6:9] = self._eye3
        self._H_mag = np.zeros((3, 9))
        self._proj9 = np.zeros((9, 9))  # r3 r3^T in the attitude block: the magnetometer's gain
        self._proj3 = self._proj9[0:3, 0:3]
        self._H_zero_rate = np.zeros((3, 9))
        self._H_zero_rate[:, 3:6] = self._eye3
        self._innovations = np.zeros((_EXTERNAL_ACCEL_WINDOW, 3))
        self._n_innovations = 0
        self._mag_strength = None
        self._mag_dip = None
        self._configure()
        self.reset()

    # ----------------------------------------------------------------- settings

    @property
    def settings(self):
        """Return the current ``FilterSettings``."""
        return self._settings

    def set_settings(self, settings):
        """Apply new settings at once, keeping the attitude, covariance and biases.

        :param settings: a ``FilterSettings``, or a mapping ``{name: value}`` of changes to the
            current settings.
        :raises ValueError: naming the setting when a value is invalid, or ``world_frame`` when
            it is changed while the filter is initialised (call ``reset()`` first).
        """
        if isinstance(settings, Mapping):
            settings = self._settings.replaced(**settings)
        elif not isinstance(settings, FilterSettings):
            raise ValueError(f'settings must be a FilterSettings, got {type(settings).__name__}')
        old = self._settings
        if self._initialized and settings.world_frame != old.world_frame:
            raise ValueError('world_frame cannot be changed while the filter is initialised; '
                             'call reset() first')
        self._settings = settings
        if settings.use_mag and not old.use_mag:
            # Heading may have drifted without the magnetometer: align on the next sample.
            self._heading_aligned = False
        if settings.learn_magnetic_reference and not old.learn_magnetic_reference:
            self._mag_strength = None
            self._mag_dip = None
        self._configure()
        if settings.sign_flip:
            self._flip_sign()

    def _configure(self):
        """Precompute the constants that depend on the settings."""
        s = self._settings
        up, north, east = (np.array(v) for v in _FRAME_AXES[s.world_frame])
        self._up = up
        self._up_z = float(up[2])  # the world's up is +-e_z in every frame
        self._g_world = s.gravity * up
        self._g_z = float(self._g_world[2])
        d = s.magnetic_declination
        self._mag_north = math.cos(d) * north + math.sin(d) * east
        self._mag_east = np.cross(self._mag_north, up)
        self._R_accel = (s.accel_noise ** 2) * self._eye3
        self._R_mag = (s.mag_noise ** 2) * self._eye3
        self._skew_block = s.a_matrix_block == 'skew'
        self._exact = s.integrator == 'exact'
        self._mean_rate = s.gyro_step_rate == 'mean'
        self._continuous = s.process_noise == 'continuous'
        self._qg = 0.25 * s.gyro_noise ** 2
        self._qbg = s.gyro_bias_noise ** 2
        self._qba = s.accel_bias_noise ** 2
        if not self._continuous:
            self._Q[:] = 0.0
            self._Q[0:3, 0:3] = self._qg * self._eye3
            self._Q[3:6, 3:6] = self._qbg * self._eye3
            self._Q[6:9, 6:9] = self._qba * self._eye3
        if not s.learn_magnetic_reference:
            self._mag_strength = s.magnetic_field_strength
            self._mag_dip = s.magnetic_dip
        self._update_mag_reference()
        self._R_zero_rate = (s.zero_rate_noise ** 2) * self._eye3
        self._Q_dt = None  # the dt of the continuous Q in self._Q
        self._mag_gating = (s.mag_norm_tolerance > 0.0 or s.mag_dip_tolerance > 0.0 or (
            s.mag_reference_time_constant > 0.0 and s.learn_magnetic_reference))
        self._F_zero_dt = None  # the dt of the zero-block F in self._F

    def _update_mag_reference(self):
        if self._mag_strength is None:
            self._m_world = None
            return
        self._m_world = self._mag_strength * (
            math.cos(self._mag_dip) * self._mag_north - math.sin(self._mag_dip) * self._up)

    # -------------------------------------------------------------------- state

    @property
    def initialized(self):
        """Return True once ``initialize()`` has run (until ``reset()``)."""
        return self._initialized

    @property
    def q(self):
        """Return the attitude ``[x, y, z, w]`` (body orientation in the world), shape (4,)."""
        return np.array(self._qt)

    @property
    def _q(self):
        """Return the attitude as an array (the state is the tuple of floats ``_qt``)."""
        return np.array(self._qt)

    @_q.setter
    def _q(self, value):
        self._qt = tuple(np.asarray(value, dtype=float).tolist())

    @property
    def P(self):
        """Return the error covariance of ``[q_e, b_g, b_a]``, shape (9, 9)."""
        return self._P.copy()

    @property
    def gyro_bias(self):
        """Return the gyro bias estimate in rad/s, body axes, shape (3,)."""
        return self._bg.copy()

    @property
    def accel_bias(self):
        """Return the accelerometer bias estimate in m/s^2, body axes, shape (3,)."""
        return self._ba.copy()

    @property
    def trace_P(self):
        """Return the trace of ``P`` (mixed units: q_e^2, (rad/s)^2, (m/s^2)^2)."""
        return float(np.trace(self._P))

    @property
    def attitude_sigma(self):
        """Return the attitude error std about the body axes in rad, ``2 sqrt(diag P_qe)``."""
        return 2.0 * np.sqrt(np.diag(self._P)[:3])

    @property
    def magnetic_reference(self):
        """Return the magnetic reference ``m`` in T, world frame, shape (3,), or None."""
        return None if self._m_world is None else self._m_world.copy()

    @property
    def heading_aligned(self):
        """Return True once a magnetometer sample has set the heading."""
        return self._heading_aligned

    @property
    def last_accel_update(self):
        """Return the ``UpdateResult`` of the last ``update_accel`` call, or None."""
        return self._last_accel

    @property
    def last_mag_update(self):
        """Return the ``UpdateResult`` of the last ``update_mag`` call, or None."""
        return self._last_mag

    @property
    def at_rest(self):
        """Return True while the rest detector holds (zero-rate updates are applied)."""
        return self._at_rest

    @property
    def rest_duration(self):
        """Return how long both rest conditions have held, in s (0 when not at rest)."""
        return self._rest_time

    @property
    def mag_disturbed(self):
        """Return True when the last magnetometer sample was skipped as disturbed."""
        return self._mag_disturbed

    @property
    def external_accel_detected(self):
        """Return True when the last accelerometer update had its R inflated (Suh)."""
        return self._external_accel

    @property
    def external_accel_covariance(self):
        """Return the last adaptive external-acceleration covariance, (m/s^2)^2, (3, 3)."""
        return self._R_external.copy()

    @property
    def skipped_updates(self):
        """Return ``{reason: count}`` of updates skipped since ``initialize()``.

        Reasons: ``accel_nis_gate`` (NIS above ``accel_nis_gate``), ``mag_disturbed`` (norm or
        dip outside the tolerances).
        """
        return dict(self._skipped)

    @property
    def zero_rate_updates(self):
        """Return the number of zero-rate updates since ``initialize()``."""
        return self._zero_rate_updates

    @property
    def external_accel_updates(self):
        """Return the number of accelerometer updates with inflated R since initialize()."""
        return self._external_accel_updates

    @property
    def mag_reference_renewals(self):
        """Return how often a long disturbance made the current field the new reference."""
        return self._mag_reference_renewals

    def orientation_covariance_world(self):
        """Return the attitude error covariance about the world axes, rad^2, shape (3, 3).

        The body rotation-vector error is ``dtheta_b = 2 q_e``; in world axes it is
        ``C^T dtheta_b``, so the result is ``C^T (4 P_qe) C`` with ``C = C(q_hat)`` (REP 103's
        orientation covariance: rotations about the world's fixed x, y, z axes).
        """
        c = _dcm(self._q)
        return c.T @ (4.0 * self._P[0:3, 0:3]) @ c

    def reset(self):
        """Return to the uninitialised state (identity attitude, zero biases, P = P0)."""
        self._initialized = False
        self._q = quat.IDENTITY.copy()
        self._b = np.zeros(6)  # [b_g, b_a]: one array, so that a reset adds both at once
        self._bg = self._b[0:3]
        self._ba = self._b[3:6]
        self._P = self._initial_covariance()
        self._gyro_prev = None
        self._heading_aligned = False
        self._last_accel = None
        self._last_mag = None
        self._reset_robust_state()
        if self._settings.learn_magnetic_reference:
            self._mag_strength = None
            self._mag_dip = None
        self._configure()

    def _reset_robust_state(self):
        """Clear the rest detector, the adaptive and disturbance state, and their counters."""
        self._time = 0.0
        self._last_accel_time = None
        self._lp_gyro = None
        self._lp_accel = None
        self._rest_gyro_ok = False
        self._rest_time = 0.0
        self._at_rest = False
        self._accel_world_lp = None
        self._innovations[:] = 0.0
        self._n_innovations = 0
        self._external_accel = False
        self._R_external = np.zeros((3, 3))
        self._mag_disturbed = False
        self._mag_disturbed_since = None
        self._mag_reference_samples = 1
        self._last_mag_time = None
        self._skipped = {'accel_nis_gate': 0, 'mag_disturbed': 0}
        self._zero_rate_updates = 0
        self._external_accel_updates = 0
        self._mag_reference_renewals = 0

    def _initial_covariance(self):
        s = self._settings
        return np.diag(np.repeat([(0.5 * s.initial_attitude_sigma) ** 2,
                                  s.initial_gyro_bias_sigma ** 2,
                                  s.initial_accel_bias_sigma ** 2], 3))

    def _flip_sign(self):
        q = self._qt
        if q[3] < 0.0:
            self._qt = (-q[0], -q[1], -q[2], -q[3])

    # ------------------------------------------------------------ initialisation

    def initialize(self, accel, mag=None):
        """Set the attitude from one accelerometer (and magnetometer) sample, ``P = P0``.

        Tilt from the accelerometer, valid at any attitude (also upside down). With ``mag``
        (and ``use_mag``) the heading comes from its horizontal part (TRIAD); without it the
        heading is zero (``to_euler`` yaw 0) and the first ``update_mag`` sets it. Biases are
        zero.

        :param accel: accelerometer reading in m/s^2, body axes, shape (3,), non-zero; assumed
            to be the gravity reaction only (vehicle at rest).
        :param mag: magnetometer reading in T, body axes, shape (3,), or None.
        :raises ValueError: on a wrong shape, non-finite or zero ``accel``.
        """
        a = _vector3(accel, 'accel')
        if not _finite(a):
            raise ValueError(f'accel must be finite, got {a!r}')
        norm = float(np.linalg.norm(a))
        if norm < 1e-9:
            raise ValueError('accel must be non-zero to give the tilt')
        m = None
        if mag is not None:
            m = _vector3(mag, 'mag')
            if not _finite(m):
                raise ValueError(f'mag must be finite, got {m!r}')
        gyro_prev = self._gyro_prev  # a sample given to predict() before, if any
        self.reset()
        self._gyro_prev = gyro_prev
        r3 = a / norm  # the world's up in body axes
        q = None
        if m is not None and self._settings.use_mag:
            q = self._triad(r3, m)
        if q is None:
            # Zero heading: C e_z of the world (= +-r3) gives roll and pitch of to_euler.
            z_b = r3 * self._up[2]
            roll = math.atan2(z_b[1], z_b[2])
            pitch = math.asin(min(1.0, max(-1.0, -z_b[0])))
            q = quat.from_euler(roll, pitch, 0.0)
        else:
            self._heading_aligned = True
            if self._mag_strength is None:
                self._learn_mag_reference(r3, m)
        self._q = np.asarray(q, dtype=float)
        if self._settings.sign_flip:
            self._flip_sign()
        s = self._settings
        c = _dcm(self._q)
        if not self._heading_aligned:
            self._set_heading_sigma(s.initial_heading_sigma)
        self._lp_accel = a.copy()
        self._accel_world_lp = c.T @ a
        self._last_accel_time = 0.0
        self._initialized = True

    def _set_heading_sigma(self, sigma):
        """Give the attitude error about the world vertical the std ``sigma`` (rad).

        The heading component is replaced (its correlations with everything else removed);
        nothing happens when both initial sigmas are equal (the default P0 is kept).
        """
        s = self._settings
        if s.initial_heading_sigma == s.initial_attitude_sigma:
            return
        v = _dcm(self._q) @ self._up  # the world vertical in body axes
        proj = self._eye3 - np.outer(v, v)
        p = self._P
        p[0:3, 3:9] = proj @ p[0:3, 3:9]
        p[3:9, 0:3] = p[0:3, 3:9].T
        p[0:3, 0:3] = proj @ p[0:3, 0:3] @ proj + (0.25 * sigma * sigma) * np.outer(v, v)

    def _triad(self, r3, m):
        """Return the TRIAD attitude of the body vertical ``r3`` and the field ``m``, or None.

        The world's up maps to ``r3`` exactly, magnetic north to ``m``'s horizontal part (both
        in body axes); None when ``m`` has no usable horizontal part.
        """
        h = m - (m @ r3) * r3
        hn = float(np.linalg.norm(h))
        mn = float(np.linalg.norm(m))
        if mn == 0.0 or hn < _MIN_HORIZONTAL_FRACTION * mn:
            return None
        b2 = h / hn
        body = np.column_stack([r3, b2, np.cross(r3, b2)])
        world = np.column_stack([self._up, self._mag_north, np.cross(self._up, self._mag_north)])
        c = body @ world.T  # C maps each world column to its body column
        return quat.from_matrix(c)

    def _learn_mag_reference(self, r3, m):
        mn = float(np.linalg.norm(m))
        self._mag_strength = mn
        self._mag_dip = math.asin(min(1.0, max(-1.0, -float(m @ r3) / mn)))
        self._update_mag_reference()

    # ---------------------------------------------------------------- prediction

    def predict(self, gyro, dt):
        """Propagate the attitude and the covariance over one step.

        The step ends at this sample. ``exact`` holds ``w = y_g - b_g`` over it, with ``y_g``
        the mean of the previous and this sample (``gyro_step_rate: mean``, the first step
        after ``initialize`` uses this sample) or this sample (``latest``); ``suh3`` applies
        ``quaternion.suh_third_order_step(q, y_g - b_g, y_g_prev - b_g, dt)`` as the reference
        did (and as ``simulate.integrate_suh3`` makes its truth). ``F`` uses the same ``w``
        (``suh3``: this sample's). Before ``initialize()`` this only remembers the sample.

        :param gyro: raw gyro reading (bias not removed) in rad/s, body axes, shape (3,).
        :param dt: time step in s, > 0.
        :raises ValueError: on a wrong shape, non-finite values or ``dt <= 0``.
        """
        y = _vector3(gyro, 'gyro')
        dt = float(dt)
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f'dt must be a finite time step > 0 s, got {dt!r}')
        y0, y1, y2 = yl = y.tolist()
        if not (math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2)):
            raise ValueError(f'gyro must be finite, got {y!r}')
        prev = self._gyro_prev
        self._gyro_prev = yl
        if not self._initialized:
            return
        b0, b1, b2 = self._bg.tolist()
        if self._exact:
            if self._mean_rate and prev is not None:
                w0 = 0.5 * (y0 + prev[0]) - b0
                w1 = 0.5 * (y1 + prev[1]) - b1
                w2 = 0.5 * (y2 + prev[2]) - b2
            else:
                w0, w1, w2 = y0 - b0, y1 - b1, y2 - b2
            q = _exact_step(*self._qt, w0, w1, w2, dt)
        else:
            w0, w1, w2 = y0 - b0, y1 - b1, y2 - b2
            w = np.array((w0, w1, w2))
            w_prev = w if prev is None else np.array(prev) - self._bg
            q = _suh3_step(self._q, w, w_prev, dt).tolist()
        if self._settings.sign_flip and q[3] < 0.0:
            q = (-q[0], -q[1], -q[2], -q[3])
        self._qt = q
        self._time += dt
        if self._settings.rest_detection:
            self._rest_gyro_window(y, dt)
        f = self._transition_f(w0, w1, w2, dt)
        p = f.dot(self._P).dot(f.T)
        p += self._process_noise(dt)
        self._P = p

    def _rest_gyro_window(self, y, dt):
        """Low-pass the raw gyro and decide the gyro half of the rest condition."""
        lp = self._lp_gyro
        if lp is None:
            lp = self._lp_gyro = y.copy()
        else:
            a = math.exp(-dt / self._settings.rest_filter_time_constant)
            lp *= a
            lp += (1.0 - a) * y
        thr2 = self._settings.rest_gyro_threshold ** 2
        d = y - lp
        self._rest_gyro_ok = float(lp @ lp) < thr2 and float(d @ d) < thr2

    @staticmethod
    def _q_exact_step(q, w, dt):
        """Return ``normalise(q (x) exp_increment(w, dt))`` (array form of the hot path)."""
        return np.array(_exact_step(*np.asarray(q, dtype=float).tolist(),
                                    *np.asarray(w, dtype=float).tolist(), dt))

    def _transition(self, w, dt):
        """Return ``F = expm(A dt)`` (9, 9) for the rate ``w`` (3,) and the current block."""
        return self._transition_f(*np.asarray(w, dtype=float).tolist(), float(dt))

    def _transition_f(self, w0, w1, w2, dt):
        """Return ``F = expm(A dt)`` for the current ``a_matrix_block`` (closed form).

        ``F`` is a work array whose bias rows stay the identity; only its upper 3x6 block
        ``[F11, F12]`` is written, from Python floats:
        ``F11 = I - s1 [w x] + c1 [w x]^2``, ``F12 = -0.5 (dt I - c1 [w x] + s2 [w x]^2)``.
        """
        f = self._F
        if not self._skew_block:
            if self._F_zero_dt != dt:
                h = -0.5 * dt
                self._F_top[...] = ((1.0, 0.0, 0.0, h, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0, h, 0.0),
                                    (0.0, 0.0, 1.0, 0.0, 0.0, h))
                self._F_zero_dt = dt
            return f
        self._F_zero_dt = None
        a, b, c = w0 * w0, w1 * w1, w2 * w2
        rate2 = a + b + c
        theta2 = rate2 * dt * dt
        if theta2 < _SMALL_ANGLE ** 2:
            s1 = dt * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0))
            c1 = dt * dt * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0))
            s2 = dt ** 3 * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0))
        else:
            rate = math.sqrt(rate2)
            sn = math.sin(rate * dt)
            s1 = sn / rate
            c1 = (1.0 - math.cos(rate * dt)) / rate2
            s2 = (dt - sn / rate) / rate2
        # [w x]^2 = w w^T - |w|^2 I (diagonal without cancellation)
        d0, d1, d2 = -(b + c), -(a + c), -(a + b)
        xy, xz, yz = w0 * w1, w0 * w2, w1 * w2
        sx, sy, sz = s1 * w0, s1 * w1, s1 * w2
        cx, cy, cz = c1 * w0, c1 * w1, c1 * w2
        cxy, cxz, cyz = c1 * xy, c1 * xz, c1 * yz
        txy, txz, tyz = s2 * xy, s2 * xz, s2 * yz
        self._F_top[...] = (
            (1.0 + c1 * d0, sz + cxy, cxz - sy,
             -0.5 * (dt + s2 * d0), -0.5 * (cz + txy), -0.5 * (txz - cy)),
            (cxy - sz, 1.0 + c1 * d1, sx + cyz,
             -0.5 * (txy - cz), -0.5 * (dt + s2 * d1), -0.5 * (cx + tyz)),
            (sy + cxz, cyz - sx, 1.0 + c1 * d2,
             -0.5 * (cy + txz), -0.5 * (tyz - cx), -0.5 * (dt + s2 * d2)))
        return f

    def _process_noise(self, dt):
        """Return ``Q_d`` (9, 9) for the step ``dt`` (a work array, rebuilt when dt changes)."""
        q = self._Q
        if not self._continuous or dt == self._Q_dt:
            return q
        qf = q.reshape(81)  # a view: write the five non-zero diagonals
        qf[0:30:10] = self._qg * dt + self._qbg * dt ** 3 / 12.0
        cross = -0.25 * self._qbg * dt * dt
        qf[3:30:10] = cross
        qf[27:54:10] = cross
        qf[30:60:10] = self._qbg * dt
        qf[60:90:10] = self._qba * dt
        self._Q_dt = dt
        return q

    # ------------------------------------------------------------------- updates

    def _measurement_covariance(self, cov, default):
        if cov is None:
            return default
        r = np.asarray(cov, dtype=float)
        if r.shape != (3, 3):
            raise ValueError(f'cov must have shape (3, 3), got {r.shape}')
        return r

    def update_accel(self, accel, cov=None):
        """Correct tilt and accelerometer bias with one accelerometer sample.

        :param accel: accelerometer reading in m/s^2, body axes, shape (3,).
        :param cov: its covariance in (m/s^2)^2, shape (3, 3), or None for
            ``accel_noise^2 I``.
        :returns: ``UpdateResult`` (also kept as ``last_accel_update``).
        :raises ValueError: on a wrong shape of ``accel`` or ``cov``.
        """
        y = _vector3(accel, 'accel')
        r = self._measurement_covariance(cov, self._R_accel)
        result = self._update_accel(y, r)
        self._last_accel = result
        return result

    def _update_accel(self, y, r):
        if not self._initialized:
            return _rejected('not_initialized')
        y0, y1, y2 = y.tolist()
        if not (math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2) and
                (r is self._R_accel or _finite(r))):
            return _rejected('non_finite')
        s = self._settings
        dt = self._time - self._last_accel_time
        self._last_accel_time = self._time
        if s.rest_detection:
            self._rest_accel_window(y, dt)
        if s.accel_lowpass_time_constant > 0.0:
            c = _dcm(self._q)
            a = math.exp(-dt / s.accel_lowpass_time_constant)
            lp = self._accel_world_lp
            lp *= a
            lp += (1.0 - a) * (c.T @ y)
            y0, y1, y2 = (c @ lp).tolist()
        # C(q) g with g = g_z e_z in every world frame: g_z times C's third column.
        e1, e2, e3, eta = self._qt
        gz = self._g_z
        c0 = 2.0 * (e1 * e3 - eta * e2) * gz
        c1 = 2.0 * (e2 * e3 + eta * e1) * gz
        c2 = (1.0 - 2.0 * (e1 * e1 + e2 * e2)) * gz
        a0, a1, a2 = self._ba.tolist()
        innovation = np.array((y0 - (c0 + a0), y1 - (c1 + a1), y2 - (c2 + a2)))
        h = self._H_accel
        _skew_items(h, 2.0 * c0, 2.0 * c1, 2.0 * c2)
        if s.adaptive_external_accel:
            r = self._adapt_external_accel(innovation, h, r)
        result = self._correct(innovation, h, r, mag=False, gate=s.accel_nis_gate)
        if result.reason == 'nis_gate':
            self._skipped['accel_nis_gate'] += 1
        return result

    def _rest_accel_window(self, y, dt):
        """Low-pass the accelerometer, update the rest state, apply the zero-rate update.

        At rest (gyro and accelerometer conditions held for ``rest_min_duration``) the
        low-passed raw gyro measures the gyro bias: ``z = lp(y_g) - b_g_hat``,
        ``H = [0, I, 0]``, ``R = zero_rate_noise^2 I``.
        """
        s = self._settings
        lp = self._lp_accel
        a = math.exp(-dt / s.rest_filter_time_constant)
        lp *= a
        lp += (1.0 - a) * y
        d = y - lp
        if self._rest_gyro_ok and float(d @ d) < s.rest_accel_threshold ** 2:
            self._rest_time += dt
        else:
            self._rest_time = 0.0
        self._at_rest = self._rest_time > 0.0 and self._rest_time >= s.rest_min_duration
        if self._at_rest and self._lp_gyro is not None:
            res = self._correct(self._lp_gyro - self._bg, self._H_zero_rate, self._R_zero_rate,
                                mag=False)
            if res.accepted:
                self._zero_rate_updates += 1

    def _adapt_external_accel(self, innovation, h, r):
        """Return ``R`` plus Suh's adaptive external-acceleration covariance (Suh 2010).

        ``U`` = mean of ``r r^T`` over the last three innovations (Suh's M = 3); with
        ``U = sum lambda_i u_i u_i^T`` and ``mu_i = u_i^T (H P H^T + R) u_i``: no external
        acceleration while ``max(lambda_i - mu_i) < external_accel_gamma``, else
        ``R_ext = sum over lambda_i > mu_i of (lambda_i - mu_i) u_i u_i^T``.
        """
        hist = self._innovations
        m = hist.shape[0]
        hist[self._n_innovations % m] = innovation
        self._n_innovations += 1
        self._external_accel = False
        self._R_external[:] = 0.0
        if self._n_innovations < m or not _finite(innovation):
            return r
        u = hist.T @ hist
        u /= m
        s0 = h @ self._P @ h.T
        s0 += r
        lam, vec = np.linalg.eigh(u)
        mu = np.einsum('ij,ik,kj->j', vec, s0, vec)
        excess = lam - mu
        if not excess.max() >= self._settings.external_accel_gamma:
            return r
        pos = excess > 0.0
        v = vec[:, pos]
        self._R_external = (v * excess[pos]) @ v.T
        self._external_accel = True
        self._external_accel_updates += 1
        return r + self._R_external

    def _accel_model(self):
        """Return the predicted accelerometer reading ``C(q_hat) g + b_a`` and ``H_a`` (3, 9).

        ``H_a`` is a view of a work array, valid until the next model evaluation.
        """
        c = _dcm(self._q) @ self._g_world
        h = self._H_accel
        _skew_items(h, 2.0 * c[0], 2.0 * c[1], 2.0 * c[2])
        return c + self._ba, h

    def _mag_model(self):
        """Return the predicted magnetometer reading ``C(q_hat) m`` and ``H_m`` (3, 9).

        ``H_m`` is a view of a work array, valid until the next model evaluation.
        """
        c = _dcm(self._q) @ self._m_world
        h = self._H_mag
        _skew_items(h, 2.0 * c[0], 2.0 * c[1], 2.0 * c[2])
        return c, h

    def update_mag(self, mag, cov=None):
        """Correct the heading (only) with one magnetometer sample.

        The first accepted sample after ``initialize()`` without a magnetometer sample sets the
        heading exactly (reason ``heading_aligned``) and, with ``learn_magnetic_reference``,
        fixes the reference's strength and dip.

        :param mag: magnetometer reading in T, body axes, shape (3,).
        :param cov: its covariance in T^2, shape (3, 3), or None for ``mag_noise^2 I``.
        :returns: ``UpdateResult`` (also kept as ``last_mag_update``).
        :raises ValueError: on a wrong shape of ``mag`` or ``cov``.
        """
        y = _vector3(mag, 'mag')
        r = self._measurement_covariance(cov, self._R_mag)
        result = self._update_mag(y, r)
        self._last_mag = result
        return result

    def _update_mag(self, y, r):
        if not self._initialized:
            return _rejected('not_initialized')
        if not self._settings.use_mag:
            return _rejected('mag_disabled')
        y0, y1, y2 = y.tolist()
        if not (math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2) and
                (r is self._R_mag or _finite(r))):
            return _rejected('non_finite')
        e1, e2, e3, eta = self._qt
        e11, e22, e33 = e1 * e1, e2 * e2, e3 * e3
        e12, e13, e23 = e1 * e2, e1 * e3, e2 * e3
        n1, n2, n3 = eta * e1, eta * e2, eta * e3
        uz = self._up_z  # the world's up is +-e_z: r3 = C(q) up = uz times C's third column
        r30 = 2.0 * (e13 - n2) * uz
        r31 = 2.0 * (e23 + n1) * uz
        r32 = (1.0 - 2.0 * (e11 + e22)) * uz
        if not self._heading_aligned:
            r3 = np.array((r30, r31, r32))
            q = self._triad(r3, y)
            if q is None:
                return _rejected('degenerate')
            if q @ self._q < 0.0:
                q = -q  # keep the sign continuous
            self._q = q
            if self._settings.sign_flip:
                self._flip_sign()
            self._heading_aligned = True
            self._set_heading_sigma(self._settings.initial_attitude_sigma)
            if self._mag_strength is None:
                self._learn_mag_reference(r3, y)
            self._mag_reference_samples = 1
            innovation = y - _dcm(self._q) @ self._m_world
            return UpdateResult(innovation, _NAN33.copy(), float('nan'), True, 'heading_aligned')
        if self._m_world is None:
            # Heading already set (initialize with mag), reference not learned yet: learn now.
            yn = float(np.linalg.norm(y))
            if yn == 0.0:
                return _rejected('degenerate')
            self._learn_mag_reference(np.array((r30, r31, r32)), y)
        if self._mag_gating and self._mag_disturbance(y, np.array((r30, r31, r32))):
            innovation = y - _dcm(self._q) @ self._m_world
            return UpdateResult(innovation, _NAN33.copy(), float('nan'), False, 'mag_disturbed')
        m0, m1, m2 = self._m_world.tolist()
        c0 = (1.0 - 2.0 * (e22 + e33)) * m0 + 2.0 * (e12 + n3) * m1 + 2.0 * (e13 - n2) * m2
        c1 = 2.0 * (e12 - n3) * m0 + (1.0 - 2.0 * (e33 + e11)) * m1 + 2.0 * (e23 + n1) * m2
        c2 = 2.0 * (e13 + n2) * m0 + 2.0 * (e23 - n1) * m1 + (1.0 - 2.0 * (e11 + e22)) * m2
        h = self._H_mag
        _skew_items(h, 2.0 * c0, 2.0 * c1, 2.0 * c2)
        innovation = np.array((y0 - c0, y1 - c1, y2 - c2))
        return self._correct(innovation, h, r, mag=True, r3=(r30, r31, r32))

    def _mag_disturbance(self, y, r3):
        """Return True when ``y`` disagrees with the reference's strength or dip (skip it).

        After ``mag_disturbance_timeout`` of continuous disagreement the sample becomes the
        new reference (strength and dip) and is used. An undisturbed sample is learned into
        the reference when ``mag_reference_time_constant > 0`` (learned references only).
        """
        s = self._settings
        yn = math.sqrt(float(y @ y))
        if yn == 0.0:
            return False  # the model update rejects nothing here; a zero field moves nothing
        dip = math.asin(min(1.0, max(-1.0, -float(y @ r3) / yn)))
        disturbed = (s.mag_norm_tolerance > 0.0 and
                     abs(yn - self._mag_strength) > s.mag_norm_tolerance * self._mag_strength) \
            or (s.mag_dip_tolerance > 0.0 and abs(dip - self._mag_dip) > s.mag_dip_tolerance)
        if not disturbed:
            self._mag_disturbed = False
            self._mag_disturbed_since = None
            tau = s.mag_reference_time_constant
            if tau > 0.0 and s.learn_magnetic_reference:
                n = self._mag_reference_samples = self._mag_reference_samples + 1
                dt = self._time - self._last_mag_time if self._last_mag_time is not None else 0.0
                a = max(1.0 / n, 1.0 - math.exp(-dt / tau))
                self._mag_strength += a * (yn - self._mag_strength)
                self._mag_dip += a * (dip - self._mag_dip)
                self._update_mag_reference()
            self._last_mag_time = self._time
            return False
        if self._mag_disturbed_since is None:
            self._mag_disturbed_since = self._time
        timeout = s.mag_disturbance_timeout
        if timeout > 0.0 and self._time - self._mag_disturbed_since >= timeout:
            self._mag_strength = yn
            self._mag_dip = dip
            self._update_mag_reference()
            self._mag_reference_renewals += 1
            self._mag_reference_samples = 1
            self._mag_disturbed = False
            self._mag_disturbed_since = None
            return False
        self._mag_disturbed = True
        self._skipped['mag_disturbed'] += 1
        self._last_mag_time = self._time
        return True

    def _correct(self, innovation, h, r, mag, r3=None, gate=0.0):
        """Apply the Kalman correction for ``innovation`` with ``H = h``, ``R = r``.

        With ``gate > 0`` an innovation whose NIS exceeds it is not applied (``nis_gate``).
        ``S`` is inverted by cofactors in Python floats; Joseph's form
        ``(I - K H) P (I - K H)^T + K R K^T`` is applied expanded, as
        ``P - K (P H^T)^T - (P H^T) K^T + K S K^T`` (the same for any gain, also the projected
        one), written ``sym(P + (K S - 2 P H^T) K^T)`` so that ``P`` stays exactly symmetric.

        :param innovation: measurement minus prediction, shape (3,).
        :param h: measurement Jacobian ``H``, shape (3, 9).
        :param r: measurement covariance ``R``, shape (3, 3).
        :param mag: True for the magnetometer: the gain's attitude rows are projected with
            ``r3 r3^T`` and its bias rows are zero.
        :param r3: the world vertical in body axes (3 floats), with ``mag``.
        """
        p = self._P
        pht = p.dot(h.T)  # (9, 3)
        s = h.dot(pht)
        s += r
        (a, b, c), (b1, d, e), (c1, e1, f) = s.tolist()
        b = (b + b1) * 0.5  # symmetric S (as 0.5 (S + S^T))
        c = (c + c1) * 0.5
        e = (e + e1) * 0.5
        s = np.array(((a, b, c), (b, d, e), (c, e, f)))
        c00 = d * f - e * e
        c01 = c * e - b * f
        c02 = b * e - c * d
        det = a * c00 + b * c01 + c * c02
        if not (det > 0.0 and math.isfinite(det)):
            return _rejected('singular_innovation_covariance', innovation, s)
        c00 /= det
        c01 /= det
        c02 /= det
        c11 = (a * f - c * c) / det
        c12 = (b * c - a * e) / det
        c22 = (a * d - b * b) / det
        z0, z1, z2 = innovation.tolist()
        v0 = c00 * z0 + c01 * z1 + c02 * z2
        v1 = c01 * z0 + c11 * z1 + c12 * z2
        v2 = c02 * z0 + c12 * z1 + c22 * z2
        nis = z0 * v0 + z1 * v1 + z2 * v2
        if gate > 0.0 and nis > gate:
            return UpdateResult(innovation, s, nis, False, 'nis_gate')
        k = pht.dot(np.array(((c00, c01, c02), (c01, c11, c12), (c02, c12, c22))))
        if mag:
            r0, r1, r2 = r3
            self._proj3[...] = ((r0 * r0, r0 * r1, r0 * r2), (r1 * r0, r1 * r1, r1 * r2),
                                (r2 * r0, r2 * r1, r2 * r2))
            k = self._proj9.dot(k)
        t = k.dot(s)
        t -= pht
        t -= pht
        t = t.dot(k.T)
        t += p
        p = t + t.T
        p *= 0.5
        self._P = p
        dx = k.dot(innovation)
        self._apply_error(dx.tolist(), dx, biases=not mag)
        return UpdateResult(innovation, s, nis, True, 'ok')

    def _apply_error(self, dx, dx_array=None, biases=True):
        """Fold the error estimate ``dx = [q_e, d b_g, d b_a]`` into the nominal state.

        ``q_hat <- normalise(q_hat (x) [q_e, 1])``, biases ``+= d b``; the error state is zero
        afterwards.

        :param dx: error-state correction, shape (9,) (a sequence of floats or an array).
        :param dx_array: the same as an array, or None.
        :param biases: False when the bias rows of ``dx`` are zero (nothing to add).
        """
        if dx_array is None:
            dx_array = np.asarray(dx, dtype=float)
        d1, d2, d3 = dx[0], dx[1], dx[2]
        e1, e2, e3, eta = self._qt
        x = eta * d1 + e1 + e2 * d3 - e3 * d2
        y = eta * d2 + e2 + e3 * d1 - e1 * d3
        z = eta * d3 + e3 + e1 * d2 - e2 * d1
        w = eta - e1 * d1 - e2 * d2 - e3 * d3
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if self._settings.sign_flip and w < 0.0:
            n = -n
        self._qt = (x / n, y / n, z / n, w / n)
        if biases:
            if self._bg.base is self._b and self._ba.base is self._b:
                self._b += dx_array[3:9]
            else:  # the bias arrays were replaced from outside
                self._bg += dx_array[3:6]
                self._ba += dx_array[6:9]
