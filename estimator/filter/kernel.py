"""The compiled filter kernel behind a small Python facade (numpy only at run time).

``KernelFilter(settings_list, node_settings)`` holds ``M`` filters (one per ``FilterSettings``,
sharing the switches and ``NodeSettings``' input rules) as the arrays of
``estimator.filter.layout``, and runs batches of events through the C kernel
(``estimator/filter/_kernel.c``): ``EstimatorCore``'s input rules, initialisation, prediction,
the accelerometer and magnetometer updates, in place, with the GIL released.

The kernel is built by ``setup.py`` (``make venv``, ``pip install -e .``, ``colcon build``). A
missing or stale build (its layout hash differs from ``layout.py``'s) raises ``ImportError``
here: there is no silent fall-back to a slower path.
"""

from dataclasses import dataclass

import numpy as np

from estimator.filter import layout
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
    """

    def __init__(self, settings_list=None, node_settings=None):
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
        _kernel.reset(self.switches, self.rules, self.params, self.coeffs, self.state.f,
                      self.state.i)

    def set_state(self, state):
        """Replace the state by a copy of ``state`` (a ``layout.State`` of ``M`` sets)."""
        if state.f.shape != self.state.f.shape:
            raise ValueError(f'state must have {self.M} sets, got {state.M}')
        self.state.f[:] = state.f
        self.state.i[:] = state.i

    def run(self, events, *, reasons=False, record=None, record_mode='full'):
        """Run a batch of events through every set, in place; return a ``RunResult``.

        :param events: ``Events``.
        :param reasons: True to return the (N, M) outcome codes.
        :param record: None (no estimates), ``'imu'`` (a row per IMU event) or an (R,) int
            array of the IMU event indices to record (sorted or not, unique).
        :param record_mode: ``'full'`` (``layout.RECORD`` columns) or ``'q'`` (the attitude).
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
        _kernel.run_events(self.switches, self.rules, self.params, self.coeffs, self.state.f,
                           self.state.i, events.kinds, events.stamps, events.values,
                           events.flags, events.covs, out.reasons, rindex, rec, mode)
        return out

    def counters(self, k=0):
        """Return set ``k``'s counters ``{reason: count}`` as ``EstimatorCore.counters``."""
        return self.state.counter_dict(k)
