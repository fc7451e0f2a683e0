"""The compiled filter kernel behind a small Python facade (numpy only at run time).

``KernelFilter(settings_list, node_settings)`` holds ``M`` filters (one per ``FilterSettings``,
sharing the switches and ``NodeSettings``' input rules) as the arrays of
``estimator.filter.layout``, and runs batches of events through the C kernel
(``estimator/filter/_kernel.c``): ``EstimatorCore``'s input rules, initialisation, prediction,
the accelerometer and magnetometer updates, in place, with the GIL released.

The kernel is built by ``setup.py`` (``make venv``, ``pip install -e .``, ``colcon build``). A
missing or stale build (its layout hash differs from ``layout.py``'s) raises ``ImportError``
here: there is no silent fall-back to a slower path. The numpy reference
(``estimator.filter.reference``, the specification, slow) is selected explicitly with
``backend='reference'``: the same facade on the same arrays (tests, benchmarks, debugging).
"""

from dataclasses import dataclass
import math

import numpy as np

from estimator.filter import layout, reference
from estimator.quaternion import rotation_matrix
from estimator.settings import FilterSettings, NodeSettings

try:
    from estimator.filter import _kernel
except ImportError as err:  # pragma: no cover (the build is part of installing)
    raise ImportError(
        'the compiled filter kernel estimator.filter._kernel is missing: build it with '
        '`make venv` (pip install -e .), `python setup.py build_ext --inplace` or colcon build'
        f' ({err})') from err

if _kernel.LAYOUT_HASH != layout.layout_hash():  # pragma: no cover (a stale build)
    raise ImportError(
        f'the compiled filter kernel is stale (layout {_kernel.LAYOUT_HASH}, layout.py '
        f'{layout.layout_hash()}): rebuild it (`python setup.py build_ext --inplace`, '
        '`make venv` after touching setup.py, or colcon build)')

RECORD_MODES = {'full': (0, layout.RECORD), 'q': (1, layout.RECORD_Q)}
# The implementations of the entry points ``reset`` and ``run_events`` on the same arrays.
BACKENDS = ('kernel', 'reference')


def backend_module(backend):
    """Return the module with the entry points of ``backend`` (one of ``BACKENDS``).

    ``'kernel'``: the compiled ``estimator.filter._kernel``; ``'reference'``: the numpy
    ``estimator.filter.reference``.

    :raises ValueError: on another name.
    """
    if backend == 'kernel':
        return _kernel
    if backend == 'reference':
        from estimator.filter import reference
        return reference
    raise ValueError(f'backend must be one of {", ".join(BACKENDS)}, got {backend!r}')


@dataclass
class Events:
    """A batch of input events (see ``estimator.filter.layout``).

    :param kinds: (N,) int8, ``layout.IMU`` or ``layout.MAG``.
    :param stamps: (N,) int64 header stamps, ns.
    :param values: (N, 6) float64: IMU gyro rad/s then specific force m/s^2, body; MAG field
        T, body, in columns 0..2.
    :param flags: (N,) int32 ``layout.FLAG_*`` bits.
    :param covs: (N, 9) float64 message covariances (row-major; read with ``FLAG_COV_GIVEN``),
        or None.
    """

    kinds: np.ndarray
    stamps: np.ndarray
    values: np.ndarray
    flags: np.ndarray
    covs: np.ndarray = None

    @classmethod
    def from_arrays(cls, kinds, stamps, values, flags=None, covs=None):
        """Return validated, C-contiguous ``Events`` of the right dtypes.

        :raises ValueError: on inconsistent shapes or an unknown kind.
        """
        kinds = np.ascontiguousarray(kinds, dtype=np.int8)
        n = kinds.shape[0]
        stamps = np.ascontiguousarray(stamps, dtype=np.int64)
        values = np.ascontiguousarray(values, dtype=np.float64)
        if kinds.ndim != 1 or stamps.shape != (n,) or values.shape != (n, 6):
            raise ValueError(f'kinds (N,), stamps (N,) and values (N, 6) expected, got '
                             f'{kinds.shape}, {stamps.shape}, {values.shape}')
        if np.any((kinds != layout.IMU) & (kinds != layout.MAG)):
            raise ValueError('kinds must be layout.IMU (0) or layout.MAG (1)')
        flags = np.zeros(n, dtype=np.int32) if flags is None else \
            np.ascontiguousarray(flags, dtype=np.int32)
        if flags.shape != (n,):
            raise ValueError(f'flags must have shape ({n},), got {flags.shape}')
        if covs is not None:
            covs = np.ascontiguousarray(covs, dtype=np.float64)
            if covs.shape != (n, 9):
                raise ValueError(f'covs must have shape ({n}, 9), got {covs.shape}')
        return cls(kinds, stamps, values, flags, covs)

    def __len__(self):
        return self.kinds.shape[0]

    def slice(self, start, stop):
        """Return the events ``start:stop`` (views)."""
        return Events(self.kinds[start:stop], self.stamps[start:stop],
                      self.values[start:stop], self.flags[start:stop],
                      None if self.covs is None else self.covs[start:stop])


def covariance_flags(covs):
    """Return the ``FLAG_COV_*`` bits and the R to use of message covariances (pre-pass).

    Each row is checked as ``estimator.core.message_covariance`` does: unknown (all zero or
    ``cov[0] == -1``) gives no flag, invalid (not finite, not symmetric, not positive
    definite, too large) ``FLAG_COV_INVALID``, valid ``FLAG_COV_GIVEN`` with its symmetric
    part as R.

    :param covs: (N, 9) float64 row-major covariances.
    :returns: ``(flags (N,) int32, r (N, 9) float64)``.
    """
    from estimator.core import COV_SYMMETRY_TOLERANCE, MAX_COVARIANCE
    c = np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3)
    n = c.shape[0]
    flags = np.zeros(n, dtype=np.int32)
    r = np.zeros((n, 3, 3))
    finite = np.all(np.isfinite(c), axis=(1, 2))
    cz = np.where(finite[:, None, None], c, 0.0)
    unknown = finite & ((cz[:, 0, 0] == -1.0) | ~np.any(cz != 0.0, axis=(1, 2)))
    scale = np.max(np.abs(cz), axis=(1, 2))
    asym = np.max(np.abs(cz - np.swapaxes(cz, 1, 2)), axis=(1, 2))
    bad = ~finite | (~unknown & ((scale > MAX_COVARIANCE) |
                                 (asym > COV_SYMMETRY_TOLERANCE * scale)))
    cand = ~bad & ~unknown
    sym = 0.5 * (cz + np.swapaxes(cz, 1, 2))
    if np.any(cand):
        eig = np.linalg.eigvalsh(sym[cand])[:, 0]
        ok = np.zeros(n, dtype=bool)
        ok[np.flatnonzero(cand)] = eig > 0.0
        bad |= cand & ~ok
        cand &= ok
    flags[bad] = layout.FLAG_COV_INVALID
    flags[cand] = layout.FLAG_COV_GIVEN
    r[cand] = sym[cand]
    return flags, r.reshape(n, 9)


@dataclass
class RunResult:
    """What ``KernelFilter.run`` returns.

    :param reasons: (N, M) int16 outcome codes (``layout.REASONS``) per event and set, or None.
    :param record: (R, M, NREC) float64 estimates (``layout.RECORD`` or ``RECORD_Q`` columns);
        NaN where the set's event yielded no estimate; or None.
    :param record_events: (R,) int64 event indices of the record's rows, or None.
    """

    reasons: np.ndarray = None
    record: np.ndarray = None
    record_events: np.ndarray = None


class KernelFilter:
    """``M`` filters with ``EstimatorCore``'s rules, run by the compiled kernel.

    :param settings_list: ``FilterSettings`` per set (one, or a list; the bool/str settings
        must agree across the sets).
    :param node_settings: ``NodeSettings`` (the input rules), default defaults.
    :param backend: ``'kernel'`` (compiled) or ``'reference'`` (numpy, the specification).
    """

    def __init__(self, settings_list=None, node_settings=None, backend='kernel'):
        self.backend = backend
        self._impl = backend_module(backend)
        if settings_list is None:
            settings_list = [FilterSettings()]
        elif isinstance(settings_list, FilterSettings):
            settings_list = [settings_list]
        settings_list = list(settings_list)
        for s in settings_list:
            if not isinstance(s, FilterSettings):
                raise ValueError(f'settings must be FilterSettings, got {type(s).__name__}')
        self.node_settings = node_settings if node_settings is not None else NodeSettings()
        if not isinstance(self.node_settings, NodeSettings):
            raise ValueError('node_settings must be a NodeSettings')
        self.settings_list = settings_list
        self.switches = layout.encode_switches(settings_list, self.node_settings)
        self.rules = layout.encode_rules(self.node_settings)
        self.params = layout.encode_params(settings_list)
        self.coeffs = layout.coefficients(self.params, self.switches)
        self.state = layout.State(len(settings_list))
        self.reset()

    @property
    def M(self):  # noqa: N802 (the set count's name in the docs)
        """Return the number of sets."""
        return self.state.M

    def reset(self):
        """Put every set into a fresh ``EstimatorCore``'s state (counters cleared)."""
        self._impl.reset(self.switches, self.rules, self.params, self.coeffs, self.state.f,
                         self.state.i)

    def set_state(self, state):
        """Replace the state by a copy of ``state`` (a ``layout.State`` of ``M`` sets)."""
        if state.f.shape != self.state.f.shape:
            raise ValueError(f'state must have {self.M} sets, got {state.M}')
        self.state.f[:] = state.f
        self.state.i[:] = state.i

    def run(self, events, *, reasons=False, record=None, record_mode='full', stops=(),
            on_stop=None):
        """Run a batch of events through every set, in place; return a ``RunResult``.

        :param events: ``Events``.
        :param reasons: True to return the (N, M) outcome codes.
        :param record: None (no estimates), ``'imu'`` (a row per IMU event) or an (R,) int
            array of the IMU event indices to record (sorted or not, unique).
        :param record_mode: ``'full'`` (``layout.RECORD`` columns) or ``'q'`` (the attitude).
        :param stops: non-decreasing event indices in ``[0, N]``: the batch is run in pieces
            that end there (the same state as one call), and ``on_stop(k, result)`` is called
            when the events ``[0, stops[k])`` have run: the state is then the one after event
            ``stops[k] - 1``, and the ``RunResult`` being filled holds the outcomes and record
            rows of those events.
        :param on_stop: the function called at each stop (with ``stops``).
        """
        if record_mode not in RECORD_MODES:
            raise ValueError(f'record_mode must be one of {sorted(RECORD_MODES)}')
        mode, block = RECORD_MODES[record_mode]
        n, m = len(events), self.M
        out = RunResult()
        if reasons:
            out.reasons = np.empty((n, m), dtype=np.int16)
        rindex = rec = None
        if record is not None:
            if isinstance(record, str):
                if record != 'imu':
                    raise ValueError("record must be None, 'imu' or an index array")
                idx = np.flatnonzero(events.kinds == layout.IMU)
            else:
                idx = np.asarray(record, dtype=np.int64)
                if np.any((idx < 0) | (idx >= n)):
                    raise ValueError('record indices must be in [0, N)')
            rindex = np.full(n, -1, dtype=np.int64)
            rindex[idx] = np.arange(len(idx))
            rec = np.empty((len(idx), m, block.size))
            out.record = rec
            out.record_events = idx
        stops = [int(s) for s in stops]
        if stops and (on_stop is None or stops[0] < 0 or stops[-1] > n or
                      any(b < a for a, b in zip(stops, stops[1:]))):
            raise ValueError('stops must be non-decreasing indices in [0, N], with on_stop')
        a = 0
        for k, b in enumerate(stops + [n]):
            if b > a:
                covs = None if events.covs is None else events.covs[a:b]
                self._impl.run_events(
                    self.switches, self.rules, self.params, self.coeffs, self.state.f,
                    self.state.i, events.kinds[a:b], events.stamps[a:b], events.values[a:b],
                    events.flags[a:b], covs, None if out.reasons is None else out.reasons[a:b],
                    None if rindex is None else rindex[a:b], rec, mode)
                a = b
            if k < len(stops):
                on_stop(k, out)
        return out

    def counters(self, k=0):
        """Return set ``k``'s counters ``{reason: count}`` as ``EstimatorCore.counters``."""
        return self.state.counter_dict(k)


def _int_field(name, kind, doc):
    """Return a read-only property of the int state field ``name`` of set 0 as ``kind``."""
    offset = layout.STATE_I.offset[name]
    return property(lambda self: kind(self._i[offset]), doc=doc)


class KernelEKF:
    """One filter with ``EstimatorCore``'s rules, driven message by message (the core's filter).

    The read-only view of the filter that ``EstimatorCore`` and its users read (``q``,
    ``P``, biases, flags, counters of the robustness features), over the kernel's state of one
    set, and the per-message entry points ``imu``/``mag`` that run one event through the
    kernel without allocating arrays.

    :param settings: ``FilterSettings``.
    :param node_settings: ``NodeSettings`` (the input rules).
    :param backend: ``'kernel'`` or ``'reference'`` (as ``KernelFilter``'s).
    """

    def __init__(self, settings=None, node_settings=None, backend='kernel'):
        self._kf = KernelFilter([settings if settings is not None else FilterSettings()],
                                node_settings, backend)
        self.state = self._kf.state
        self._kinds = np.zeros(1, dtype=np.int8)
        self._stamps = np.zeros(1, dtype=np.int64)
        self._values = np.zeros((1, 6))
        self._flags = np.zeros(1, dtype=np.int32)
        self._covs = np.zeros((1, 9))
        self._reasons = np.zeros((1, 1), dtype=np.int16)
        self._rindex = np.zeros(1, dtype=np.int64)
        self._record = np.zeros((1, 1, layout.RECORD.size))
        self.record = self._record[0, 0]
        self._f = self.state.f[0]
        self._i = self.state.i[0]
        self._sl = {name: layout.STATE_F.slice(name) for name in layout.STATE_F.names()}
        k = self._kf
        # The kernel's per-message calls: the arrays bound once (only ever written in place).
        self._bound = _kernel.bind(k.switches, k.rules, k.params, k.coeffs, k.state.f,
                                   k.state.i, self.record) if backend == 'kernel' else None
        self.estimated = False
        self._fo = dict(layout.STATE_F.offset)

    # --- running ------------------------------------------------------------------------

    @property
    def backend(self):
        """Return the backend's name (``'kernel'`` or ``'reference'``)."""
        return self._kf.backend

    def _run(self, kind, stamp_ns, flags, cov):
        k = self._kf
        self._kinds[0] = kind
        self._stamps[0] = stamp_ns
        self._flags[0] = flags
        if cov is not None:
            self._covs[0] = cov
        k._impl.run_events(k.switches, k.rules, k.params, k.coeffs, k.state.f, k.state.i,
                           self._kinds, self._stamps, self._values, self._flags,
                           None if cov is None else self._covs, self._reasons, self._rindex,
                           self._record, 0)
        return int(self._reasons[0, 0])

    def imu(self, stamp_ns, gyro, accel, flags=0, cov=None):
        """Run one IMU message; return its outcome code (``layout.REASONS``).

        When it yields an estimate (``estimated`` is then True) ``record`` holds it
        (``layout.RECORD`` columns).

        :param stamp_ns: header stamp, int ns.
        :param gyro: 3 floats, rad/s, body. :param accel: 3 floats, m/s^2, body.
        :param flags: ``layout.FLAG_*`` bits.
        :param cov: the accelerometer R (9 floats, row-major) with ``FLAG_COV_GIVEN``.
        """
        if cov is None and self._bound is not None:
            g0, g1, g2 = gyro
            a0, a1, a2 = accel
            code = _kernel.imu(self._bound, stamp_ns, g0, g1, g2, a0, a1, a2, flags)
            self.estimated = code >= 256
            return code & 255
        v = self._values[0]
        v[0], v[1], v[2] = gyro
        v[3], v[4], v[5] = accel
        self._rindex[0] = 0
        code = self._run(layout.IMU, stamp_ns, flags, cov)
        self.estimated = not math.isnan(self.record[0])
        return code

    def mag(self, stamp_ns, field, flags=0, cov=None):
        """Run one magnetometer message (field in T, body); return its outcome code."""
        if cov is None and self._bound is not None:
            m0, m1, m2 = field
            return _kernel.mag(self._bound, stamp_ns, m0, m1, m2, flags)
        v = self._values[0]
        v[0], v[1], v[2] = field
        v[3] = v[4] = v[5] = 0.0
        self._rindex[0] = -1
        return self._run(layout.MAG, stamp_ns, flags, cov)

    def reset(self):
        """Return to a fresh core's state (uninitialised filter, no stamps, counters zero)."""
        self._kf.reset()

    def run(self, events, record=None, record_mode='full', stops=(), on_stop=None):
        """Run a batch of ``Events``; return the ``RunResult`` (with the outcome codes).

        ``record``, ``record_mode``, ``stops`` and ``on_stop``: see ``KernelFilter.run``.
        """
        return self._kf.run(events, reasons=True, record=record, record_mode=record_mode,
                            stops=stops, on_stop=on_stop)

    def counter_array(self):
        """Return a copy of the (N_REASONS,) int64 counters."""
        return self.state.i[0, layout.STATE_I.slice('counters')].copy()

    # --- settings -----------------------------------------------------------------------

    @property
    def settings(self):
        """Return the current ``FilterSettings``."""
        return self._kf.settings_list[0]

    @property
    def node_settings(self):
        """Return the ``NodeSettings`` whose input rules apply."""
        return self._kf.node_settings

    def set_settings(self, settings=None, node_settings=None):
        """Apply new settings, keeping the attitude, covariance and biases.

        :raises ValueError: when ``world_frame`` changes while the filter is initialised.
        """
        k = self._kf
        old = self.settings
        new = settings if settings is not None else old
        if self.initialized and new.world_frame != old.world_frame:
            raise ValueError('world_frame cannot be changed while the filter is initialised; '
                             'call reset() first')
        ns = node_settings if node_settings is not None else k.node_settings
        k.settings_list = [new]
        k.node_settings = ns
        k.switches[:] = layout.encode_switches([new], ns)
        k.rules[:] = layout.encode_rules(ns)
        k.params[:] = layout.encode_params([new])
        k.coeffs[:] = layout.coefficients(k.params, k.switches)
        st = self.state
        if new.use_mag and not old.use_mag:
            st.heading_aligned = 0  # the heading may have drifted: align on the next sample
        if new.learn_magnetic_reference and not old.learn_magnetic_reference:
            st.mag_strength = np.nan
            st.mag_dip = np.nan
        if not new.learn_magnetic_reference:
            st.mag_strength = new.magnetic_field_strength
            st.mag_dip = new.magnetic_dip
        strength, dip = float(st.mag_strength[0]), float(st.mag_dip[0])
        if np.isnan(strength):
            st.mag_ref = np.full(3, np.nan)
        else:
            cd, sd = math.cos(dip), math.sin(dip)
            n = k.coeffs[0, layout.COEFFS.slice('mag_north')]
            u = k.coeffs[0, layout.COEFFS.slice('up')]
            st.mag_ref = [strength * (cd * n[j] - sd * u[j]) for j in range(3)]
        if new.sign_flip and st.q[0, 3] < 0.0:
            st.q = -st.q[0]

    # --- the filter's view -------------------------------------------------------------

    def _fv(self, name):
        return self._f[self._sl[name]].copy()

    initialized = _int_field('initialized', bool, 'True once initialised (until a reset).')
    heading_aligned = _int_field('heading_aligned', bool,
                                 'True once a magnetometer sample has set the heading.')
    at_rest = _int_field('at_rest', bool, 'True while the rest detector holds.')
    mag_disturbed = _int_field('mag_disturbed', bool,
                               'True when the last magnetometer sample was disturbed.')
    external_accel_detected = _int_field('external_accel', bool,
                                         'True when the last update had its R inflated.')
    zero_rate_updates = _int_field('zero_rate_updates', int,
                                   'Zero-rate updates since the initialisation.')
    external_accel_updates = _int_field(
        'external_accel_updates', int,
        'Accelerometer updates with inflated R since the initialisation.')
    mag_reference_renewals = _int_field('mag_reference_renewals', int,
                                        'References renewed by the disturbance timeout.')
    mag_new_field_renewals = _int_field('mag_new_field_renewals', int,
                                        'References renewed by a new field (rotating).')
    mag_reduced_gain_updates = _int_field(
        'mag_reduced_gain_updates', int,
        'Disturbed samples used with an inflated R (mag_max_rejection_time spent).')
    rest_duration = property(lambda self: float(self._f[self._fo['rest_time']]),
                             doc='How long both rest conditions have held, s.')

    @property
    def q(self):
        """Return the attitude ``[x, y, z, w]`` (body orientation in the world), shape (4,)."""
        return self._fv('q')

    @property
    def P(self):  # noqa: N802 (the field name)
        """Return the error covariance of ``[q_e, b_g, b_a]``, shape (9, 9)."""
        return self._fv('P').reshape(9, 9)

    @property
    def gyro_bias(self):
        """Return the gyro bias estimate in rad/s, body axes, shape (3,)."""
        return self._fv('gyro_bias')

    @property
    def accel_bias(self):
        """Return the accelerometer bias estimate in m/s^2, body axes, shape (3,)."""
        return self._fv('accel_bias')

    @property
    def trace_P(self):  # noqa: N802 (the field name)
        """Return the trace of ``P``, summed in the kernel's order (as its record has it)."""
        diag = self._f[self._sl['P']][0::10].tolist()
        t = diag[0]
        for x in diag[1:]:
            t += x
        return t

    @property
    def attitude_sigma(self):
        """Return the attitude error std about the body axes in rad, ``2 sqrt(diag P_qe)``."""
        return 2.0 * np.sqrt(np.diag(self._f[self._sl['P']].reshape(9, 9))[:3])

    @property
    def magnetic_reference(self):
        """Return the magnetic reference in T, world frame, shape (3,), or None."""
        m = self._fv('mag_ref')
        return None if np.isnan(m[0]) else m

    @property
    def external_accel_covariance(self):
        """Return the last adaptive external-acceleration covariance, (m/s^2)^2, (3, 3)."""
        return self._fv('R_external').reshape(3, 3)

    @property
    def skipped_updates(self):
        """Return ``{reason: count}`` of updates skipped since the initialisation."""
        return {'accel_nis_gate': int(self.state.skipped_nis[0]),
                'mag_disturbed': int(self.state.skipped_mag_disturbed[0])}

    def orientation_covariance_world(self):
        """Return the attitude error covariance about the world axes, rad^2, shape (3, 3).

        ``C^T (4 P_qe) C`` with ``C = C(q)``, with the published factors
        (``published_tilt_variance_scale``, ``published_heading_variance_scale``) and the
        consider terms of ``published_gyro_scale_sigma`` and ``published_accel_bias_sigma``
        (``reference.published_covariance``) as the kernel records it with every estimate:
        the kernel's own function on the kernel backend (the diagnostics ask for it per
        report), the same formula in numpy on the reference's.
        """
        if self._bound is not None:
            return np.array(_kernel.covariance(self._bound)).reshape(3, 3)
        p = self._f[self._sl['P']].reshape(9, 9)[0:3, 0:3]
        c = rotation_matrix(self._f[self._sl['q']])
        out = reference.published_covariance(
            c, p, self._fv('gyro_scale_sensitivity').reshape(9, 3), self.settings)
        return 0.5 * (out + out.T)
