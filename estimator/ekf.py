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
one), evaluated expanded so that ``P`` stays exactly symmetric (``_correct``,
``_correct_heading``), then reset (``_apply_error``): ``q_hat <- normalise(q_hat (x)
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

# Flat indices (C order) into P (9, 9): rows 0..2, then columns 0..2 of rows 3..8 (in the
# order P[3, 0], P[3, 1], P[3, 2], P[4, 0], ...).
_ATTITUDE_ROWS_COLUMNS = np.array(
    list(range(27)) + [9 * j + i for j in range(3, 9) for i in range(3)])
# Flat indices of the entries above the diagonal in P's rows 0..2, and of their mirror images.
_ATTITUDE_UPPER = np.array([9 * i + j for i in range(3) for j in range(i + 1, 9)])
_ATTITUDE_LOWER = np.array([9 * j + i for i in range(3) for j in range(i + 1, 9)])


class UpdateResult:
    """Outcome of one measurement update (read-only attributes).

    :param innovation: measurement minus prediction, shape (3,), body axes, unit of the
        measurement (m/s^2 or T); NaN when nothing was computed. May be given as a tuple of 3
        floats: the array is made on first access (the filter's hot path does not need it).
    :param S: innovation covariance, shape (3, 3), unit squared; NaN when not computed. May
        be given as its upper triangle ``(s00, s01, s02, s11, s12, s22)`` (floats), made into
        the symmetric array on first access.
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

    @property
    def innovation(self):
        """Return the measurement minus the prediction, shape (3,)."""
        v = self._innovation
        if type(v) is tuple:
            v = self._innovation = np.array(v)
        return v

    @property
    def S(self):  # noqa: N802 (the field name)
        """Return the innovation covariance, shape (3, 3)."""
        s = self._S
        if type(s) is tuple:
            s = self._S = _sym33(s)
        return s

    nis = property(lambda self: self._nis, doc='Normalised innovation squared.')
    accepted = property(lambda self: self._accepted, doc='True when the state changed.')
    reason = property(lambda self: self._reason, doc='Why (``ok`` when accepted).')

    def __repr__(self):
        return (f'UpdateResult(innovation={self.innovation!r}, S={self.S!r}, '
                f'nis={self._nis!r}, accepted={self._accepted!r}, reason={self._reason!r})')


def _rejected(reason, innovation=None, s=None):
    """Return a rejected ``UpdateResult``; innovation and S NaN unless given (as floats)."""
    return UpdateResult(_NAN3.copy() if innovation is None else innovation,
                        _NAN33.copy() if s is None else s, float('nan'), False, reason)


def _sym33(s):
    """Return the symmetric 3x3 array of the upper triangle ``(a, b, c, d, e, f)``."""
    a, b, c, d, e, f = s
    return np.array(((a, b, c), (b, d, e), (c, e, f)))


def _dcm(q):
    """Return ``C(q)`` (eq. 6.15) of a unit quaternion as a (3, 3) array, without validation."""
    return np.array(_dcm_floats(*q))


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


def _dcm_floats(e1, e2, e3, eta):
    """Return the rows of ``C(q)`` (eq. 6.15) as three 3-tuples of floats (hot path)."""
    e11, e22, e33 = e1 * e1, e2 * e2, e3 * e3
    e12, e13, e23 = e1 * e2, e1 * e3, e2 * e3
    n1, n2, n3 = eta * e1, eta * e2, eta * e3
    return ((1.0 - 2.0 * (e22 + e33), 2.0 * (e12 + n3), 2.0 * (e13 - n2)),
            (2.0 * (e12 - n3), 1.0 - 2.0 * (e33 + e11), 2.0 * (e23 + n1)),
            (2.0 * (e13 + n2), 2.0 * (e23 - n1), 1.0 - 2.0 * (e11 + e22)))


def _inv_sym3(a, b, c, d, e, f):
    """Return the inverse of ``[[a, b, c], [b, d, e], [c, e, f]]`` by cofactors, or None.

    :returns: the inverse's upper triangle ``(m00, m01, m02, m11, m12, m22)`` (floats), or
        None when the determinant is not positive and finite.
    """
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if not (det > 0.0 and math.isfinite(det)):
        return None
    return (c00 / det, c01 / det, c02 / det,
            (a * f - c * c) / det, (b * c - a * e) / det, (a * d - b * b) / det)


def _inv_spd3(s):
    """Return the inverse of the symmetric 3x3 matrix ``s`` (cofactors), or None if singular."""
    m = _inv_sym3(s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2])
    if m is None:
        return None
    m00, m01, m02, m11, m12, m22 = m
    return np.array(((m00, m01, m02), (m01, m11, m12), (m02, m12, m22)))


def _cholesky3(a, b, c, d, e, f):
    """Return the Cholesky factor ``L`` of ``[[a, b, c], [b, d, e], [c, e, f]]``, or None.

    :returns: the lower triangle ``(l00, l10, l11, l20, l21, l22)`` of ``L`` with
        ``L L^T = S`` (floats), or None when ``S`` is not numerically positive definite.
    """
    if not (a > 0.0 and math.isfinite(a)):
        return None
    l00 = math.sqrt(a)
    l10 = b / l00
    l20 = c / l00
    r = d - l10 * l10
    if not r > 0.0:
        return None
    l11 = math.sqrt(r)
    l21 = (e - l20 * l10) / l11
    r = f - l20 * l20 - l21 * l21
    if not (r > 0.0 and math.isfinite(r)):
        return None
    return (l00, l10, l11, l20, l21, math.sqrt(r))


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
        self._F = np.eye(9)
        self._F_top = self._F[0:3, 0:6]
        self._F_T = self._F.T
        self._Q = np.zeros((9, 9))
        self._H_accel = np.zeros((3, 9))
        self._H_accel[:, 6:9] = self._eye3
        self._H_mag = np.zeros((3, 9))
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
        self._up_t = tuple(up.tolist())
        self._up_z = float(up[2])  # the world's up is +-e_z in every frame
        self._g_world = s.gravity * up
        self._g_z = float(self._g_world[2])
        d = s.magnetic_declination
        self._mag_north = math.cos(d) * north + math.sin(d) * east
        self._mag_north_t = tuple(self._mag_north.tolist())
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
        if not s.learn_magnetic_reference:
            self._mag_strength = s.magnetic_field_strength
            self._mag_dip = s.magnetic_dip
        self._update_mag_reference()
        self._R_zero_rate = (s.zero_rate_noise ** 2) * self._eye3
        self._Q_dt = None  # the dt of the process noise in self._Q
        self._mag_gating = (s.mag_norm_tolerance > 0.0 or s.mag_dip_tolerance > 0.0 or (
            s.mag_reference_time_constant > 0.0 and s.learn_magnetic_reference))

    def _update_mag_reference(self):
        """Set the magnetic reference ``m`` (floats ``_mw``, T, world) from strength and dip."""
        strength = self._mag_strength
        if strength is None:
            self._mw = None
            return
        cd, sd = math.cos(self._mag_dip), math.sin(self._mag_dip)
        (n0, n1, n2), (u0, u1, u2) = self._mag_north_t, self._up_t
        self._mw = (strength * (cd * n0 - sd * u0), strength * (cd * n1 - sd * u1),
                    strength * (cd * n2 - sd * u2))

    @property
    def _m_world(self):
        """Return the magnetic reference as an array (3,), T, world frame, or None."""
        return None if self._mw is None else np.array(self._mw)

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
    def _bg(self):
        """Return the gyro bias estimate as an array (3,) (the state is the tuple ``_bt``)."""
        return np.array(self._bt[0:3])

    @_bg.setter
    def _bg(self, value):
        self._bt = tuple(_vector3(value, 'gyro bias').tolist()) + self._bt[3:6]

    @property
    def _ba(self):
        """Return the accelerometer bias estimate as an array (3,)."""
        return np.array(self._bt[3:6])

    @_ba.setter
    def _ba(self, value):
        self._bt = self._bt[0:3] + tuple(_vector3(value, 'accel bias').tolist())

    @property
    def P(self):
        """Return the error covariance of ``[q_e, b_g, b_a]``, shape (9, 9)."""
        return self._P.copy()

    @property
    def gyro_bias(self):
        """Return the gyro bias estimate in rad/s, body axes, shape (3,)."""
        return np.array(self._bt[0:3])

    @property
    def accel_bias(self):
        """Return the accelerometer bias estimate in m/s^2, body axes, shape (3,)."""
        return np.array(self._bt[3:6])

    @property
    def trace_P(self):
        """Return the trace of ``P`` (mixed units: q_e^2, (rad/s)^2, (m/s^2)^2)."""
        return float(self._P.trace())

    @property
    def attitude_sigma(self):
        """Return the attitude error std about the body axes in rad, ``2 sqrt(diag P_qe)``."""
        return 2.0 * np.sqrt(np.diag(self._P)[:3])

    @property
    def magnetic_reference(self):
        """Return the magnetic reference ``m`` in T, world frame, shape (3,), or None."""
        return self._m_world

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
        orientation covariance: rotations about the world's fixed x, y, z axes). Computed in
        floats (the core calls it for every IMU message), exactly symmetric.
        """
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = _dcm_floats(*self._qt)
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = self._P[0:3, 0:3].tolist()
        # A = 4 P_qe C, then the upper triangle of C^T A.
        a00 = 4.0 * (p00 * c00 + p01 * c10 + p02 * c20)
        a01 = 4.0 * (p00 * c01 + p01 * c11 + p02 * c21)
        a02 = 4.0 * (p00 * c02 + p01 * c12 + p02 * c22)
        a10 = 4.0 * (p01 * c00 + p11 * c10 + p12 * c20)
        a11 = 4.0 * (p01 * c01 + p11 * c11 + p12 * c21)
        a12 = 4.0 * (p01 * c02 + p11 * c12 + p12 * c22)
        a20 = 4.0 * (p02 * c00 + p12 * c10 + p22 * c20)
        a21 = 4.0 * (p02 * c01 + p12 * c11 + p22 * c21)
        a22 = 4.0 * (p02 * c02 + p12 * c12 + p22 * c22)
        return _sym33((c00 * a00 + c10 * a10 + c20 * a20, c00 * a01 + c10 * a11 + c20 * a21,
                       c00 * a02 + c10 * a12 + c20 * a22, c01 * a01 + c11 * a11 + c21 * a21,
                       c01 * a02 + c11 * a12 + c21 * a22, c02 * a02 + c12 * a12 + c22 * a22))

    def reset(self):
        """Return to the uninitialised state (identity attitude, zero biases, P = P0)."""
        self._initialized = False
        self._q = quat.IDENTITY.copy()
        self._bt = (0.0,) * 6  # [b_g, b_a] as floats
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
        self._lp_accel = tuple(a.tolist())
        self._accel_world_lp = tuple((c.T @ a).tolist())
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
        block = proj @ p[0:3, 0:3] @ proj
        block += block.T
        block *= 0.5  # exactly symmetric
        p[0:3, 0:3] = block + (0.25 * sigma * sigma) * np.outer(v, v)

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
        b0, b1, b2 = self._bt[0:3]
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
            self._rest_gyro_window(y0, y1, y2, dt)
        self._propagate_covariance(w0, w1, w2, dt)

    def _rest_gyro_window(self, y0, y1, y2, dt):
        """Low-pass the raw gyro and decide the gyro half of the rest condition.

        :param y0: raw gyro x, y, z in rad/s, body axes (also ``y1``, ``y2``).
        :param dt: time step in s.
        """
        lp = self._lp_gyro
        if lp is None:
            l0, l1, l2 = y0, y1, y2
        else:
            a = math.exp(-dt / self._settings.rest_filter_time_constant)
            b = 1.0 - a
            l0, l1, l2 = a * lp[0] + b * y0, a * lp[1] + b * y1, a * lp[2] + b * y2
        self._lp_gyro = (l0, l1, l2)
        thr2 = self._settings.rest_gyro_threshold ** 2
        d0, d1, d2 = y0 - l0, y1 - l1, y2 - l2
        self._rest_gyro_ok = (l0 * l0 + l1 * l1 + l2 * l2 < thr2 and
                              d0 * d0 + d1 * d1 + d2 * d2 < thr2)

    @staticmethod
    def _q_exact_step(q, w, dt):
        """Return ``normalise(q (x) exp_increment(w, dt))`` (array form of the hot path)."""
        return np.array(_exact_step(*np.asarray(q, dtype=float).tolist(),
                                    *np.asarray(w, dtype=float).tolist(), dt))

    def _transition(self, w, dt):
        """Return ``F = expm(A dt)`` (9, 9) for the rate ``w`` (3,) and the current block."""
        return self._transition_f(*np.asarray(w, dtype=float).tolist(), float(dt))

    def _transition_f(self, w0, w1, w2, dt):
        """Return ``F = expm(A dt)`` (9, 9) for the current ``a_matrix_block`` (closed form).

        ``F`` is a work array whose bias rows stay the identity; its upper 3x6 block
        ``[F11, F12]`` is ``_transition_top``.
        """
        self._F_top.flat = self._transition_top(w0, w1, w2, dt)
        return self._F

    def _transition_top(self, w0, w1, w2, dt):
        """Return the upper 3x6 block ``[F11, F12]`` of ``F`` as 18 floats (row-major).

        ``skew``: ``F11 = I - s1 [w x] + c1 [w x]^2``,
        ``F12 = -0.5 (dt I - c1 [w x] + s2 [w x]^2)``; ``zero``: ``[I, -0.5 dt I]``.

        :param w0: rate held over the step, x, y, z in rad/s (also ``w1``, ``w2``).
        :param dt: step in s.
        """
        if not self._skew_block:
            h = -0.5 * dt
            return (1.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, h, 0.0,
                    0.0, 0.0, 1.0, 0.0, 0.0, h)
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
        return (1.0 + c1 * d0, sz + cxy, cxz - sy,
                -0.5 * (dt + s2 * d0), -0.5 * (cz + txy), -0.5 * (txz - cy),
                cxy - sz, 1.0 + c1 * d1, sx + cyz,
                -0.5 * (txy - cz), -0.5 * (dt + s2 * d1), -0.5 * (cx + tyz),
                sy + cxz, cyz - sx, 1.0 + c1 * d2,
                -0.5 * (cy + txz), -0.5 * (tyz - cx), -0.5 * (dt + s2 * d2))

    def _process_noise(self, dt):
        """Return ``Q_d`` (9, 9) for the step ``dt`` (a work array, rebuilt when dt changes)."""
        q = self._Q
        if dt == self._Q_dt:
            return q
        if self._continuous:
            q11 = self._qg * dt + self._qbg * dt ** 3 / 12.0
            q12, q22, q33 = -0.25 * self._qbg * dt * dt, self._qbg * dt, self._qba * dt
        else:
            q11, q12, q22, q33 = self._qg, 0.0, self._qbg, self._qba
        qf = q.reshape(81)  # a view: write the five non-zero diagonals
        qf[0:30:10] = q11
        qf[3:30:10] = q12
        qf[27:54:10] = q12
        qf[30:60:10] = q22
        qf[60:90:10] = q33
        self._Q_dt = dt
        return q

    def _propagate_covariance(self, w0, w1, w2, dt):
        """Set ``P <- F P F^T + Q_d`` for the rate ``w`` (rad/s) held over ``dt`` (s).

        ``F`` is the identity outside its attitude rows, so ``F P F^T`` equals ``P`` in the
        bias block exactly and round-off can make it asymmetric only in the attitude rows and
        columns: their upper triangle is copied onto the lower one, so that ``P`` stays exactly
        symmetric (the updates keep it so).
        """
        self._F_top.flat = self._transition_top(w0, w1, w2, dt)
        p = self._F.dot(self._P).dot(self._F_T)
        p += self._Q if dt == self._Q_dt else self._process_noise(dt)
        p.put(_ATTITUDE_LOWER, p.take(_ATTITUDE_UPPER))
        self._P = p

    # ------------------------------------------------------------------- updates

    def _measurement_covariance(self, cov):
        """Return a message covariance ``cov`` as an array (3, 3), or raise ValueError."""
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
        r = self._R_accel if cov is None else self._measurement_covariance(cov)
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
            self._rest_accel_window(y0, y1, y2, dt)
        if s.accel_lowpass_time_constant > 0.0:
            y0, y1, y2 = self._lowpass_world(y0, y1, y2, dt)
        # C(q) g with g = g_z e_z in every world frame: g_z times C's third column.
        e1, e2, e3, eta = self._qt
        gz = self._g_z
        c0 = 2.0 * (e1 * e3 - eta * e2) * gz
        c1 = 2.0 * (e2 * e3 + eta * e1) * gz
        c2 = (1.0 - 2.0 * (e1 * e1 + e2 * e2)) * gz
        _, _, _, a0, a1, a2 = self._bt
        z = (y0 - (c0 + a0), y1 - (c1 + a1), y2 - (c2 + a2))
        h = self._H_accel
        _skew_items(h, 2.0 * c0, 2.0 * c1, 2.0 * c2)
        if s.adaptive_external_accel:
            r = self._adapt_external_accel(np.array(z), h, r)
        result = self._correct(z, h, r, gate=s.accel_nis_gate)
        if result.reason == 'nis_gate':
            self._skipped['accel_nis_gate'] += 1
        return result

    def _lowpass_world(self, y0, y1, y2, dt):
        """Low-pass the specific force in the world frame; return it in body axes (3 floats).

        ``lp <- a lp + (1 - a) C^T y`` with ``a = exp(-dt / accel_lowpass_time_constant)``,
        then ``C lp`` with ``C = C(q_hat)``; m/s^2.

        :param y0: accelerometer x, y, z in m/s^2, body axes (also ``y1``, ``y2``).
        :param dt: time since the last accelerometer update in s.
        """
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = _dcm_floats(*self._qt)
        a = math.exp(-dt / self._settings.accel_lowpass_time_constant)
        b = 1.0 - a
        l0, l1, l2 = self._accel_world_lp
        l0 = a * l0 + b * (c00 * y0 + c10 * y1 + c20 * y2)
        l1 = a * l1 + b * (c01 * y0 + c11 * y1 + c21 * y2)
        l2 = a * l2 + b * (c02 * y0 + c12 * y1 + c22 * y2)
        self._accel_world_lp = (l0, l1, l2)
        return (c00 * l0 + c01 * l1 + c02 * l2, c10 * l0 + c11 * l1 + c12 * l2,
                c20 * l0 + c21 * l1 + c22 * l2)

    def _rest_accel_window(self, y0, y1, y2, dt):
        """Low-pass the accelerometer, update the rest state, apply the zero-rate update.

        At rest (gyro and accelerometer conditions held for ``rest_min_duration``) the
        low-passed raw gyro measures the gyro bias: ``z = lp(y_g) - b_g_hat``,
        ``H = [0, I, 0]``, ``R = zero_rate_noise^2 I``.

        :param y0: accelerometer x, y, z in m/s^2, body axes (also ``y1``, ``y2``).
        :param dt: time since the last accelerometer update in s.
        """
        s = self._settings
        l0, l1, l2 = self._lp_accel
        a = math.exp(-dt / s.rest_filter_time_constant)
        b = 1.0 - a
        l0, l1, l2 = a * l0 + b * y0, a * l1 + b * y1, a * l2 + b * y2
        self._lp_accel = (l0, l1, l2)
        d0, d1, d2 = y0 - l0, y1 - l1, y2 - l2
        if self._rest_gyro_ok and d0 * d0 + d1 * d1 + d2 * d2 < s.rest_accel_threshold ** 2:
            self._rest_time += dt
        else:
            self._rest_time = 0.0
        self._at_rest = self._rest_time > 0.0 and self._rest_time >= s.rest_min_duration
        if self._at_rest and self._lp_gyro is not None:
            g0, g1, g2 = self._lp_gyro
            b0, b1, b2 = self._bt[0:3]
            res = self._correct((g0 - b0, g1 - b1, g2 - b2), self._H_zero_rate,
                                self._R_zero_rate)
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
        r = self._R_mag if cov is None else self._measurement_covariance(cov)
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
        r3 = (r30, r31, r32)
        if self._mw is None:
            # Heading already set (initialize with mag), reference not learned yet: learn now.
            yn = float(np.linalg.norm(y))
            if yn == 0.0:
                return _rejected('degenerate')
            self._learn_mag_reference(np.array(r3), y)
        disturbed = self._mag_gating and self._mag_disturbance(y0, y1, y2, r3)
        m0, m1, m2 = self._mw  # after the gate: it may have learned the sample
        c0 = (1.0 - 2.0 * (e22 + e33)) * m0 + 2.0 * (e12 + n3) * m1 + 2.0 * (e13 - n2) * m2
        c1 = 2.0 * (e12 - n3) * m0 + (1.0 - 2.0 * (e33 + e11)) * m1 + 2.0 * (e23 + n1) * m2
        c2 = 2.0 * (e13 + n2) * m0 + 2.0 * (e23 - n1) * m1 + (1.0 - 2.0 * (e11 + e22)) * m2
        z = (y0 - c0, y1 - c1, y2 - c2)
        if disturbed:
            return UpdateResult(z, _NAN33.copy(), float('nan'), False, 'mag_disturbed')
        return self._correct_heading(z, (c0, c1, c2), r, r3)

    def _mag_disturbance(self, y0, y1, y2, r3):
        """Return True when the sample disagrees with the reference's strength or dip (skip it).

        After ``mag_disturbance_timeout`` of continuous disagreement the sample becomes the
        new reference (strength and dip) and is used. An undisturbed sample is learned into
        the reference when ``mag_reference_time_constant > 0`` (learned references only).

        :param y0: magnetometer x, y, z in T, body axes (also ``y1``, ``y2``).
        :param r3: the world vertical in body axes (3 floats, unit).
        """
        s = self._settings
        yn = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if yn == 0.0:
            return False  # the model update rejects nothing here; a zero field moves nothing
        dot = y0 * r3[0] + y1 * r3[1] + y2 * r3[2]
        dip = math.asin(min(1.0, max(-1.0, -dot / yn)))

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

    def _correct(self, z, h, r, gate=0.0):
        """Apply the Kalman correction for the innovation ``z`` with ``H = h``, ``R = r``.

        With ``gate > 0`` an innovation whose NIS exceeds it is not applied (``nis_gate``).
        ``S = H P H^T + R`` is symmetrised and factored, ``S = L L^T``, in Python floats;
        ``M = L^-T L^-1`` is its inverse and the gain is ``K = P H^T M``. Joseph's form
        ``(I - K H) P (I - K H)^T + K R K^T = P - K (P H^T)^T - (P H^T) K^T + K S K^T`` is
        applied as ``P - B B^T + U U^T`` with ``B = P H^T L^-T`` and
        ``U = K L - B = P H^T (M L - L^-T)``: the same for any gain (``K S K^T = (K L)
        (K L)^T``, ``K (P H^T)^T = (K L) B^T``); ``U U^T`` is the second-order term of the
        gain's error (``U = 0`` for the exact ``S^-1``). One product gives ``B``, ``U`` and
        the correction ``K z = P H^T (M z)``; ``B B^T`` and ``U U^T`` are exactly symmetric
        (numpy computes a product with its own transpose with ``syrk`` and mirrors it), so
        ``P`` stays exactly symmetric.

        :param z: measurement minus prediction, 3 floats, unit of the measurement.
        :param h: measurement Jacobian ``H``, shape (3, 9).
        :param r: measurement covariance ``R``, shape (3, 3), unit squared.
        :param gate: NIS gate, or 0 for none.
        :returns: ``UpdateResult``; rejected (``singular_innovation_covariance``) when ``S``
            is not numerically positive definite.
        """
        p = self._P
        hp = h.dot(p)  # H P = (P H^T)^T, (3, 9)
        (a, b, c), (b1, d, e), (c1, e1, f) = hp.dot(h.T).tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()
        b = ((b + r01) + (b1 + r10)) * 0.5  # symmetric S (as 0.5 (S + S^T))
        c = ((c + r02) + (c1 + r20)) * 0.5
        e = ((e + r12) + (e1 + r21)) * 0.5
        s = (a + r00, b, c, d + r11, e, f + r22)
        ll = _cholesky3(*s)
        if ll is None:
            return _rejected('singular_innovation_covariance', z, s)
        l00, l10, l11, l20, l21, l22 = ll
        i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22  # L^-1 (lower triangular)
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = (l10 * l21 - l11 * l20) * i00 * i11 * i22
        z0, z1, z2 = z
        w0 = i00 * z0  # L^-1 z
        w1 = i10 * z0 + i11 * z1
        w2 = i20 * z0 + i21 * z1 + i22 * z2
        nis = w0 * w0 + w1 * w1 + w2 * w2
        if gate > 0.0 and nis > gate:
            return UpdateResult(z, s, nis, False, 'nis_gate')
        m00 = i00 * i00 + i10 * i10 + i20 * i20  # M = L^-T L^-1
        m01 = i10 * i11 + i20 * i21
        m02 = i20 * i22
        m11 = i11 * i11 + i21 * i21
        m12 = i21 * i22
        m22 = i22 * i22
        # Rows of [B, U, K z]^T = W H P: W = [L^-1; L^T M - L^-1; (M z)^T], (7, 3).
        w = np.array((
            i00, 0.0, 0.0, i10, i11, 0.0, i20, i21, i22,
            l00 * m00 + l10 * m01 + l20 * m02 - i00, l00 * m01 + l10 * m11 + l20 * m12,
            l00 * m02 + l10 * m12 + l20 * m22,
            l11 * m01 + l21 * m02 - i10, l11 * m11 + l21 * m12 - i11, l11 * m12 + l21 * m22,
            l22 * m02 - i20, l22 * m12 - i21, l22 * m22 - i22,
            i00 * w0 + i10 * w1 + i20 * w2, i11 * w1 + i21 * w2, i22 * w2)).reshape(7, 3)
        y = w.dot(hp)  # (7, 9)
        bt, ut = y[0:3], y[3:6]
        p -= bt.T.dot(bt)
        p += ut.T.dot(ut)
        self._apply_error(y[6].tolist())
        return UpdateResult(z, s, nis, True, 'ok')

    def _correct_heading(self, z, c, r, u):
        """Apply the magnetometer correction: heading only, biases untouched.

        ``H = [2 [c x], 0, 0]`` with ``c = C(q_hat) m``; the gain ``P H^T S^-1`` gets its
        attitude rows projected with ``u u^T`` (``u`` the world vertical in body axes) and
        its bias rows zeroed, i.e. ``K = e k^T`` with ``e = [u, 0, 0]`` (9) and
        ``k = S^-1 (P H^T)^T e``: rank one. Joseph's form for this gain,
        ``P - K (P H^T)^T - (P H^T) K^T + K S K^T = P - e g^T - g e^T`` with
        ``g = P H^T k - (k^T S k / 2) e``, changes only the attitude rows and columns of
        ``P``. ``H`` is zero outside the attitude columns, so only ``P[0:3, :]`` enters: all of
        it is done in Python floats and the new rows and columns are written back at once,
        symmetric by construction. The attitude correction is ``K z = (k . z) u``.

        :param z: innovation ``y - c``, 3 floats, T.
        :param c: predicted reading ``C(q_hat) m``, 3 floats, T.
        :param r: measurement covariance ``R``, shape (3, 3), T^2.
        :param u: the world vertical in body axes, 3 floats (unit).
        :returns: ``UpdateResult``.
        """
        p = self._P
        ((p00, p01, p02, p03, p04, p05, p06, p07, p08),
         (_, p11, p12, p13, p14, p15, p16, p17, p18),
         (_, _, p22, p23, p24, p25, p26, p27, p28)) = p[0:3].tolist()
        h0, h1, h2 = 2.0 * c[0], 2.0 * c[1], 2.0 * c[2]
        # T = P_qq H_s^T with H_s = [h x]: row i is h x P[i, 0:3].
        t00, t01, t02 = h1 * p02 - h2 * p01, h2 * p00 - h0 * p02, h0 * p01 - h1 * p00
        t10, t11, t12 = h1 * p12 - h2 * p11, h2 * p01 - h0 * p12, h0 * p11 - h1 * p01
        t20, t21, t22 = h1 * p22 - h2 * p12, h2 * p02 - h0 * p22, h0 * p12 - h1 * p02
        # S = H_s T + R, upper triangle (column l of H_s T is h x T[:, l]).
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()
        s = (h1 * t20 - h2 * t10 + r00, h1 * t21 - h2 * t11 + 0.5 * (r01 + r10),
             h1 * t22 - h2 * t12 + 0.5 * (r02 + r20), h2 * t01 - h0 * t21 + r11,
             h2 * t02 - h0 * t22 + 0.5 * (r12 + r21), h0 * t12 - h1 * t02 + r22)
        m = _inv_sym3(*s)
        if m is None:
            return _rejected('singular_innovation_covariance', z, s)
        m00, m01, m02, m11, m12, m22 = m
        s00, s01, s02, s11, s12, s22 = s
        z0, z1, z2 = z
        v0 = m00 * z0 + m01 * z1 + m02 * z2  # M z
        v1 = m01 * z0 + m11 * z1 + m12 * z2
        v2 = m02 * z0 + m12 * z1 + m22 * z2
        nis = z0 * v0 + z1 * v1 + z2 * v2
        u0, u1, u2 = u
        a0 = u0 * t00 + u1 * t10 + u2 * t20  # a = (P H^T)^T e = T^T u
        a1 = u0 * t01 + u1 * t11 + u2 * t21
        a2 = u0 * t02 + u1 * t12 + u2 * t22
        k0 = m00 * a0 + m01 * a1 + m02 * a2  # k = M a
        k1 = m01 * a0 + m11 * a1 + m12 * a2
        k2 = m02 * a0 + m12 * a1 + m22 * a2
        hs = 0.5 * (k0 * (s00 * k0 + s01 * k1 + s02 * k2) +  # k^T S k / 2
                    k1 * (s01 * k0 + s11 * k1 + s12 * k2) +
                    k2 * (s02 * k0 + s12 * k1 + s22 * k2))
        # g = P H^T k - hs e, P H^T k = P[:, 0:3] w with w = H_s^T k = k x h.
        w0, w1, w2 = k1 * h2 - k2 * h1, k2 * h0 - k0 * h2, k0 * h1 - k1 * h0
        g0 = w0 * p00 + w1 * p01 + w2 * p02 - hs * u0
        g1 = w0 * p01 + w1 * p11 + w2 * p12 - hs * u1
        g2 = w0 * p02 + w1 * p12 + w2 * p22 - hs * u2
        g3 = w0 * p03 + w1 * p13 + w2 * p23
        g4 = w0 * p04 + w1 * p14 + w2 * p24
        g5 = w0 * p05 + w1 * p15 + w2 * p25
        g6 = w0 * p06 + w1 * p16 + w2 * p26
        g7 = w0 * p07 + w1 * p17 + w2 * p27
        g8 = w0 * p08 + w1 * p18 + w2 * p28
        # P - e g^T - g e^T: rows 0..2 (the attitude block symmetric: each entry is
        # p_ij - (u_i g_j + g_i u_j)), then the same values as columns 0..2 of rows 3..8.
        q01 = p01 - (u0 * g1 + g0 * u1)
        q02 = p02 - (u0 * g2 + g0 * u2)
        q12 = p12 - (u1 * g2 + g1 * u2)
        x3, x4, x5, x6, x7, x8 = (p03 - u0 * g3, p04 - u0 * g4, p05 - u0 * g5,
                                  p06 - u0 * g6, p07 - u0 * g7, p08 - u0 * g8)
        y3, y4, y5, y6, y7, y8 = (p13 - u1 * g3, p14 - u1 * g4, p15 - u1 * g5,
                                  p16 - u1 * g6, p17 - u1 * g7, p18 - u1 * g8)
        z3, z4, z5, z6, z7, z8 = (p23 - u2 * g3, p24 - u2 * g4, p25 - u2 * g5,
                                  p26 - u2 * g6, p27 - u2 * g7, p28 - u2 * g8)
        p.put(_ATTITUDE_ROWS_COLUMNS, (
            p00 - 2.0 * u0 * g0, q01, q02, x3, x4, x5, x6, x7, x8,
            q01, p11 - 2.0 * u1 * g1, q12, y3, y4, y5, y6, y7, y8,
            q02, q12, p22 - 2.0 * u2 * g2, z3, z4, z5, z6, z7, z8,
            x3, y3, z3, x4, y4, z4, x5, y5, z5, x6, y6, z6, x7, y7, z7, x8, y8, z8))
        kz = k0 * z0 + k1 * z1 + k2 * z2
        self._apply_error((kz * u0, kz * u1, kz * u2), biases=False)
        return UpdateResult(z, s, nis, True, 'ok')

    def _apply_error(self, dx, biases=True):
        """Fold the error estimate ``dx = [q_e, d b_g, d b_a]`` into the nominal state.

        ``q_hat <- normalise(q_hat (x) [q_e, 1])``, biases ``+= d b``; the error state is zero
        afterwards.

        :param dx: error-state correction, 9 floats (a sequence or an array of shape (9,));
            only ``q_e`` (3) is read when ``biases`` is False.
        :param biases: False when the bias rows of ``dx`` are zero (nothing to add).
        """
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
            b = self._bt
            self._bt = (b[0] + dx[3], b[1] + dx[4], b[2] + dx[5],
                        b[3] + dx[6], b[4] + dx[7], b[5] + dx[8])
