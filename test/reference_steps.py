"""One set of the numpy reference driven through the filter's own steps (tests only).

``ReferenceSteps(settings)`` holds a one-set state of ``estimator.filter.layout`` and calls the
reference's filter functions below the input rules (``estimator.filter.reference``):
``initialize(accel, mag)``, ``predict(gyro, dt)``, ``update_accel(y, R)``, ``update_mag(y, R)``,
so that a test can check the filter's algebra and behaviour step by step (Jacobians,
initialisation, one update) without the message rules of ``EstimatorCore``. Reading the state:
``q``, ``P``, the biases and the robustness features' fields (the names of the facade
``estimator.filter.kernel.KernelEKF``), ``record()`` (the estimate as the record has it).

``capture(name)`` records the arguments of a reference function while a block runs (the
measurement matrix and the innovation the updates build, for the Jacobian checks).
"""

from contextlib import contextmanager
from types import SimpleNamespace

import numpy as np

from estimator.filter import layout, reference as ref
from estimator.settings import FilterSettings, NodeSettings


class ReferenceSteps:
    """One filter set of the reference, stepped by its filter functions.

    :param settings: ``FilterSettings`` (default defaults).
    """

    def __init__(self, settings=None):
        self.settings = settings if settings is not None else FilterSettings()
        if not isinstance(self.settings, FilterSettings):
            raise ValueError('settings must be a FilterSettings')
        ns = NodeSettings()
        self.switches = layout.encode_switches([self.settings], ns)
        self.rules = layout.encode_rules(ns)
        self.params = layout.encode_params([self.settings])
        self.coeffs = layout.coefficients(self.params, self.switches)
        self.state = layout.State(1)
        ref.reset(self.switches, self.rules, self.params, self.coeffs, self.state.f,
                  self.state.i)
        self.set = ref._sets(self.switches, self.rules, self.params, self.coeffs,
                             self.state.f, self.state.i)[0]
        self.x = self.set.x

    # --- the filter's steps ---------------------------------------------------------------

    def initialize(self, accel, mag=None):
        """Initialise from ``accel`` (m/s^2, body) and ``mag`` (T, body, or None); return ok."""
        return ref.filter_initialize(self.set, np.asarray(accel, dtype=float),
                                     None if mag is None else np.asarray(mag, dtype=float))

    def predict(self, gyro, dt):
        """Propagate over ``dt`` s with the raw gyro sample ``gyro`` (rad/s, body)."""
        ref.filter_predict(self.set, np.asarray(gyro, dtype=float), float(dt))

    def update_accel(self, accel, cov=None):
        """Apply one accelerometer sample (m/s^2, body; R ``cov`` (3, 3) or the configured).

        :returns: ``(accepted, reason, nis)`` as a namespace.
        """
        r = self.set.c.r_accel * np.eye(3) if cov is None else np.asarray(cov, dtype=float)
        out = ref.filter_update_accel(self.set, np.asarray(accel, dtype=float), r)
        return SimpleNamespace(accepted=out[0], reason=out[1], nis=out[2])

    def update_mag(self, field, cov=None):
        """Apply one magnetometer sample (T, body; R ``cov`` (3, 3) or the configured)."""
        r = self.set.c.r_mag * np.eye(3) if cov is None else np.asarray(cov, dtype=float)
        out = ref.filter_update_mag(self.set, np.asarray(field, dtype=float), r)
        return SimpleNamespace(accepted=out[0], reason=out[1], nis=out[2])

    # --- reading --------------------------------------------------------------------------

    def record(self):
        """Return the estimate's record as ``{layout.RECORD field: value}``."""
        out = np.zeros((1, layout.RECORD.size))
        ref.write_record(self.x, out[0], 0, self.set.p)
        view = layout.View(layout.RECORD, out)
        return {name: getattr(view, name)[0] for name in layout.RECORD.names()}

    q = property(lambda self: self.x.q.copy(), doc='Attitude x, y, z, w, shape (4,).')
    P = property(lambda self: self.x.P.copy(), doc='Error covariance (9, 9).')
    gyro_bias = property(lambda self: self.x.gyro_bias.copy(), doc='rad/s, body, (3,).')
    accel_bias = property(lambda self: self.x.accel_bias.copy(), doc='m/s^2, body, (3,).')
    initialized = property(lambda self: bool(self.x.initialized))
    heading_aligned = property(lambda self: bool(self.x.heading_aligned))
    at_rest = property(lambda self: bool(self.x.at_rest))
    rest_duration = property(lambda self: self.x.rest_time)
    mag_disturbed = property(lambda self: bool(self.x.mag_disturbed))
    external_accel_detected = property(lambda self: bool(self.x.external_accel))
    zero_rate_updates = property(lambda self: self.x.zero_rate_updates)
    external_accel_updates = property(lambda self: self.x.external_accel_updates)
    mag_reference_renewals = property(lambda self: self.x.mag_reference_renewals)

    @property
    def magnetic_reference(self):
        """Return the magnetic reference, T, world (3,), or None while it is not known."""
        m = self.x.mag_ref.copy()
        return None if np.isnan(m[0]) else m

    @property
    def attitude_sigma(self):
        """Return ``2 sqrt(diag P_qe)``, rad, body axes (3,)."""
        return 2.0 * np.sqrt(np.diag(self.x.P)[0:3])

    @property
    def skipped_updates(self):
        """Return ``{'accel_nis_gate': n, 'mag_disturbed': n}``."""
        return {'accel_nis_gate': self.x.skipped_nis,
                'mag_disturbed': self.x.skipped_mag_disturbed}


@contextmanager
def capture(name):
    """Record the positional arguments of every call of ``reference.<name>`` in a list.

    Arrays are copied at the call (the state's fields are views, written later).

    :param name: a function of ``estimator.filter.reference`` (e.g. ``'_gain_terms'``).
    """
    calls = []
    original = getattr(ref, name)

    def spy(*args, **kwargs):
        calls.append(tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args))
        return original(*args, **kwargs)

    setattr(ref, name, spy)
    try:
        yield calls
    finally:
        setattr(ref, name, original)
