"""The filter's state, settings and events as arrays: the one layout both backends share.

Everything the filter (driven by ``EstimatorCore``'s input rules) knows lives
in the arrays described here, with a set axis first so that ``M`` filters with different
numeric settings run at once. Neither backend (the numpy reference, the C kernel) keeps
anything outside them.

* ``SWITCHES``: what a run shares: the bool and str ``FilterSettings`` plus the rule
  ``use_message_covariance``, encoded as small ints, (NS,) int64.
* ``RULES``: the run-wide numeric input rules of ``NodeSettings``, (NR,) float64, the
  magnetometer calibration (``mag_hard_iron`` b, T, and ``mag_soft_iron`` S) included.
* ``PARAMS``: every numeric ``FilterSettings`` field per set, (M, NP) float64.
* ``COEFFS``: coefficients derived from params and switches by ``coefficients`` (in Python,
  so both backends use bit-identical values), (M, NC) float64.
* ``STATE_F`` / ``STATE_I``: the complete state, (M, NF) float64 and (M, NI) int64.
* ``REASONS``: the outcome codes of an event (``ok``, ``initialized`` and every rejection or
  skip); ``counters`` in the state counts each per set, named as ``EstimatorCore.counters``.
* Events: ``kinds`` (N,) int8 (``IMU``/``MAG``), ``stamps`` (N,) int64 ns, ``values`` (N, 6)
  float64 (IMU: gyro rad/s then specific force m/s^2, body; MAG: field T, body, in the first
  three), ``flags`` (N,) int32 (``FLAG_*`` bits), ``covs`` (N, 9) float64 (the message's
  accelerometer or magnetometer covariance, row-major, read when ``FLAG_COV_GIVEN``).
* ``RECORD``: the estimate recorded per IMU event that yields one, (R, M, NREC) float64.

``python -m estimator.filter.layout --header`` prints ``layout.h``, the C view of all this
(offsets, codes and ``LAYOUT_HASH``); the committed header must equal it (a test checks).
"""

from dataclasses import dataclass, fields
import hashlib
import math
import sys

import numpy as np

from estimator.settings import FilterSettings, NodeSettings


@dataclass(frozen=True)
class Field:
    """One named field of a block: ``size`` consecutive items of the block's dtype.

    :param name: the field's name (also the attribute of a view).
    :param shape: shape per set, e.g. ``(4,)``, ``(9, 9)`` or ``()`` for a scalar.
    :param unit: physical unit ('' when none, 'bool' for a 0/1 flag).
    :param doc: one line saying what it is.
    """

    name: str
    shape: tuple
    unit: str
    doc: str

    @property
    def size(self):
        """Return the number of items of the field."""
        return int(np.prod(self.shape)) if self.shape else 1


class Block:
    """An ordered list of fields laid out one after another in one dimension.

    :param name: the block's name (the C prefix).
    :param dtype: numpy dtype of the block.
    :param field_list: the ``Field`` items in order.
    """

    def __init__(self, name, dtype, field_list):
        self.name = name
        self.dtype = np.dtype(dtype)
        self.fields = tuple(field_list)
        self.offset = {}
        self.by_name = {}
        n = 0
        for f in self.fields:
            if f.name in self.by_name:
                raise ValueError(f'duplicate field {f.name!r} in {name}')
            self.offset[f.name] = n
            self.by_name[f.name] = f
            n += f.size
        self.size = n

    def slice(self, name):
        """Return the slice of the field ``name`` in the block's dimension."""
        o = self.offset[name]
        return slice(o, o + self.by_name[name].size)

    def names(self):
        """Return the field names in order."""
        return [f.name for f in self.fields]


# ------------------------------------------------------------------- switches

WORLD_FRAMES = ('enu', 'ned', 'nwu')
A_MATRIX_BLOCKS = ('skew', 'zero')
INTEGRATORS = ('exact', 'suh3')
GYRO_STEP_RATES = ('mean', 'latest')
PROCESS_NOISE_MODELS = ('continuous', 'per_step')

# name -> choices (a str setting, encoded as the index) or None (a bool, 0/1).
_SWITCH_CHOICES = {
    'world_frame': WORLD_FRAMES, 'a_matrix_block': A_MATRIX_BLOCKS,
    'integrator': INTEGRATORS, 'gyro_step_rate': GYRO_STEP_RATES,
    'process_noise': PROCESS_NOISE_MODELS,
}
_FILTER_SWITCHES = tuple(f.name for f in fields(FilterSettings)
                         if isinstance(f.default, (bool, str)))
SWITCHES = Block('SW', np.int64, [
    Field(name, (), 'code' if name in _SWITCH_CHOICES else 'bool',
          (f'index into {"/".join(_SWITCH_CHOICES[name])}' if name in _SWITCH_CHOICES
           else 'FilterSettings flag'))
    for name in _FILTER_SWITCHES] + [
    Field('use_message_covariance', (), 'bool', 'NodeSettings: use a message covariance')])

# ---------------------------------------------------------------------- rules

RULE_NAMES = ('max_gyro_rate', 'max_accel', 'free_fall_threshold', 'accel_rejection_threshold',
              'time_jump_threshold', 'max_dt', 'mag_max_lag', 'max_gap', 'gap_nis_threshold',
              'gap_rate_uncertainty')
# The static magnetometer calibration m = S (m_raw - b) is a run-wide input rule (a property
# of the sensor on its hull, not a tuning): applied to every magnetometer sample after the
# finite / plausible / stamp checks (which judge the raw message) and before the filter (the
# pending sample of the initialisation included); a message covariance C becomes S C S^T.
# The identity and zero defaults skip it (the default path is bit for bit unchanged).
MAG_CALIBRATION_RULES = {'mag_hard_iron': (3,), 'mag_soft_iron': (3, 3)}
_NODE_FIELDS = {f.name: f for f in fields(NodeSettings)}
RULES = Block('RU', np.float64, [
    Field(name, (), _NODE_FIELDS[name].metadata['unit'], 'NodeSettings input rule')
    for name in RULE_NAMES] + [
    Field(name, shape, _NODE_FIELDS[name].metadata['unit'],
          'NodeSettings magnetometer calibration m = S (m_raw - b), row-major')
    for name, shape in MAG_CALIBRATION_RULES.items()])

# --------------------------------------------------------------------- params

PARAMS = Block('PA', np.float64, [
    Field(f.name, (), f.metadata['unit'], 'FilterSettings')
    for f in fields(FilterSettings) if isinstance(f.default, float)])

# ---------------------------------------------------------------------- coeffs

COEFFS = Block('CO', np.float64, [
    Field('up', (3,), '', "the world's up in world axes"),
    Field('mag_north', (3,), '', 'magnetic north (true north turned by the declination), world'),
    Field('mag_west', (3,), '', 'up x mag_north (third world column of TRIAD), world'),
    Field('g_z', (), 'm/s^2', 'z of the gravity reaction vector g_world = gravity * up'),
    Field('r_accel', (), '(m/s^2)^2', 'accel_noise^2 (R_accel = r_accel I)'),
    Field('r_mag', (), 'T^2', 'mag_noise^2 (R_mag = r_mag I)'),
    Field('r_zero_rate', (), '(rad/s)^2', 'zero_rate_noise^2'),
    Field('qg', (), '', '0.25 gyro_noise^2 (attitude-error noise density or per step)'),
    Field('qbg', (), '', 'gyro_bias_noise^2'),
    Field('qba', (), '', 'accel_bias_noise^2'),
    Field('p0', (3,), '', 'initial P diagonal: (0.5 sigma_att)^2, sigma_bg^2, sigma_ba^2'),
    Field('mag_gating', (), 'bool', '1.0 when a norm/dip gate or reference learning is on'),
])

# The world frames' (up, true north, east) unit vectors.
FRAME_AXES = {
    'enu': ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),
    'ned': ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    'nwu': ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
}

# ---------------------------------------------------------------------- reasons

REASONS = (
    'ok',                       # the event was used (IMU: predicted and updated)
    'initialized',              # IMU: the filter was initialised from it
    'heading_aligned',          # MAG: it set the heading (TRIAD)
    'mag_pending',              # MAG: kept for the initialisation (filter not initialised)
    'mag_disabled',             # MAG: use_mag is off (not counted)
    'imu_nonfinite', 'imu_implausible', 'imu_no_gyro', 'imu_zero_stamp',
    'imu_duplicate_stamp', 'imu_out_of_order', 'time_jump_back', 'imu_gap', 'imu_no_tilt',
    'mag_nonfinite', 'mag_implausible', 'mag_zero_stamp', 'mag_stale',
    'accel_not_provided', 'accel_saturated', 'gyro_saturated', 'accel_free_fall',
    'accel_off_gravity', 'accel_cov_invalid', 'mag_cov_invalid',
    'accel_nis_gate', 'accel_singular_innovation_covariance', 'accel_non_finite',
    'mag_disturbed', 'mag_singular_innovation_covariance', 'mag_degenerate', 'mag_non_finite',
    'filter_nonfinite',
    'reset',                    # EstimatorCore.reset() (counted by the facade)
    'imu_gap_bridged',          # IMU: a gap > max_dt bridged (prior kept, covariance grown)
    'imu_gap_inconsistent',     # IMU: after a bridged gap the accelerometer NIS exceeded
                                # gap_nis_threshold: re-initialised from it
)
REASON = {name: i for i, name in enumerate(REASONS)}
# Outcomes that are not counted in EstimatorCore.counters.
UNCOUNTED = ('ok', 'initialized', 'heading_aligned', 'mag_pending', 'mag_disabled')

# Values no sensor of an AUV reports: such a message is rejected as corrupt, whatever the
# settings (they keep the filter's arithmetic far from overflow); per component.
PLAUSIBLE_GYRO = 1.0e3   # rad/s
PLAUSIBLE_ACCEL = 1.0e4  # m/s^2
PLAUSIBLE_MAG = 1.0      # T
# A bridged IMU gap grows the attitude error std by at most this (rad): beyond, the prior
# says no more than a fresh initialisation would.
GAP_MAX_SIGMA = 1.0

# ---------------------------------------------------------------------- events

IMU, MAG = 0, 1
FLAG_NO_GYRO = 1          # angular_velocity_covariance[0] == -1
FLAG_NO_ACCEL = 2         # linear_acceleration_covariance[0] == -1
FLAG_COV_GIVEN = 4        # covs holds the message covariance to use as R (valid)
FLAG_COV_INVALID = 8      # the message covariance was invalid (counted, configured R used)
FLAGS = {'NO_GYRO': FLAG_NO_GYRO, 'NO_ACCEL': FLAG_NO_ACCEL, 'COV_GIVEN': FLAG_COV_GIVEN,
         'COV_INVALID': FLAG_COV_INVALID}

# ---------------------------------------------------------------------- state

STATE_F = Block('SF', np.float64, [
    Field('q', (4,), '', 'attitude [x, y, z, w] (C(q) maps world to body)'),
    Field('gyro_bias', (3,), 'rad/s', 'gyro bias estimate, body'),
    Field('accel_bias', (3,), 'm/s^2', 'accelerometer bias estimate, body'),
    Field('P', (9, 9), '', 'error covariance of [q_e, b_g, b_a] (q_e^2, (rad/s)^2, (m/s^2)^2)'),
    Field('gyro_prev', (3,), 'rad/s', 'previous raw gyro sample (valid with has_gyro_prev)'),
    Field('time', (), 's', 'filter time: sum of the predicted dt since initialisation'),
    Field('last_accel_time', (), 's', 'filter time of the last accelerometer update'),
    Field('lp_gyro', (3,), 'rad/s', 'rest detector: low-passed raw gyro (has_lp_gyro)'),
    Field('lp_accel', (3,), 'm/s^2', 'rest detector: low-passed accelerometer'),
    Field('rest_time', (), 's', 'rest detector: how long both rest conditions held'),
    Field('accel_world_lp', (3,), 'm/s^2', 'low-passed specific force, world'),
    Field('innovations', (3, 3), 'm/s^2', 'adaptive: ring of the last accelerometer innovations'),
    Field('R_external', (3, 3), '(m/s^2)^2', 'adaptive: last external-acceleration covariance'),
    Field('mag_strength', (), 'T', 'magnetic reference strength (NaN: not learned yet)'),
    Field('mag_dip', (), 'rad', 'magnetic reference dip (NaN: not learned yet)'),
    Field('mag_ref', (3,), 'T', 'magnetic reference vector m, world (NaN: none)'),
    Field('mag_disturbed_since', (), 's', 'filter time the disturbance began (NaN: none)'),
    Field('last_mag_time', (), 's', 'filter time of the last gated magnetometer sample (NaN)'),
    Field('pending_mag', (3,), 'T', 'core: latest magnetometer sample before initialisation'),
    Field('last_dt', (), 's', 'core: dt of the last predicted step (NaN: none)'),
    Field('last_nis_accel', (), '', 'core: NIS of the last accelerometer update (NaN)'),
    Field('last_nis_mag', (), '', 'core: NIS of the last magnetometer update (NaN)'),
    Field('mag_candidate_strength', (), 'T', 'new field: candidate strength (NaN: none)'),
    Field('mag_candidate_dip', (), 'rad', 'new field: candidate dip (NaN: none)'),
    Field('mag_candidate_time', (), 's', 'new field: rotating time the candidate held'),
    Field('mag_lp_gyro', (3,), 'rad/s', 'new field: low-passed raw gyro (has_mag_lp_gyro)'),
    Field('mag_rejection_time', (), 's', 'rejection time spent of mag_max_rejection_time'),
    Field('accel_gated_since', (), 's',
          'filter time the accelerometer NIS went above the gate (NaN: below it)'),
    Field('accel_external_power', (), '(m/s^2)^2',
          'low-passed |C^T y - lp|^2: power of the specific force about its world low-pass'),
    Field('mag_iron_weight', (), '', 'online hard iron: weight W of the sphere fit (0: none)'),
    Field('mag_iron_mean', (3,), 'T', 'online hard iron: weighted mean of the samples m'),
    Field('mag_iron_mean_square', (), 'T^2', 'online hard iron: weighted mean of |m|^2'),
    Field('mag_iron_covariance', (3, 3), 'T^2', 'online hard iron: weighted covariance of m'),
    Field('mag_iron_cross', (3,), 'T^3', 'online hard iron: weighted covariance of m, |m|^2'),
    Field('mag_iron_square_variance', (), 'T^4', 'online hard iron: weighted variance of |m|^2'),
    Field('mag_iron_offset', (3,), 'T', 'online hard iron: offset b applied (sensor axes)'),
    Field('mag_iron_reference_offset', (3,), 'T',
          'online hard iron: b when the heading and reference were last (re)aligned'),
    Field('gyro_scale_error', (3,), '', 'online gyro scale: estimate s, rate = (1 + s) y'),
    Field('gyro_scale_sensitivity', (9, 3), '',
          'online gyro scale: V = d[q_e, b_g, b_a] / ds of the filter (two-stage)'),
    Field('gyro_scale_covariance', (3, 3), '', 'online gyro scale: covariance of s'),
])

STATE_I = Block('SI', np.int64, [
    Field('initialized', (), 'bool', 'the filter has been initialised'),
    Field('heading_aligned', (), 'bool', 'a magnetometer sample has set the heading'),
    Field('has_gyro_prev', (), 'bool', 'gyro_prev is valid'),
    Field('has_lp_gyro', (), 'bool', 'lp_gyro is valid'),
    Field('rest_gyro_ok', (), 'bool', 'rest detector: the gyro half of the rest condition'),
    Field('at_rest', (), 'bool', 'rest detector: at rest (zero-rate updates applied)'),
    Field('n_innovations', (), 'count', 'adaptive: innovations seen (ring index = n % 3)'),
    Field('external_accel', (), 'bool', 'adaptive: the last update had its R inflated'),
    Field('mag_disturbed', (), 'bool', 'the last magnetometer sample was disturbed'),
    Field('mag_reference_samples', (), 'count', 'samples in the learned reference mean'),
    Field('skipped_nis', (), 'count', 'filter: accelerometer updates skipped by the NIS gate'),
    Field('skipped_mag_disturbed', (), 'count', 'filter: magnetometer samples skipped'),
    Field('zero_rate_updates', (), 'count', 'filter: zero-rate updates applied'),
    Field('external_accel_updates', (), 'count', 'filter: updates with inflated R'),
    Field('mag_reference_renewals', (), 'count', 'filter: references renewed by the timeout'),
    Field('has_last_imu', (), 'bool', 'core: last_imu_ns is valid'),
    Field('last_imu_ns', (), 'ns', 'core: stamp of the last IMU message used'),
    Field('has_pending_mag', (), 'bool', 'core: pending_mag is valid'),
    Field('imu_count', (), 'count', 'core: IMU messages that yielded an estimate'),
    Field('mag_count', (), 'count', 'core: magnetometer messages accepted by the rules'),
    Field('last_accel_reason', (), 'code', 'REASON of the last accelerometer update (-1)'),
    Field('last_mag_reason', (), 'code', 'REASON of the last magnetometer update (-1)'),
    Field('counters', (len(REASONS),), 'count', 'core counters, indexed by REASON'),
    Field('has_mag_lp_gyro', (), 'bool', 'mag_lp_gyro is valid'),
    Field('mag_new_field_renewals', (), 'count', 'filter: references renewed by a new field'),
    Field('mag_reduced_gain_updates', (), 'count', 'filter: disturbed samples used with R '
          'inflated (mag_max_rejection_time)'),
    Field('accel_gate_timeouts', (), 'count',
          'filter: accelerometer updates above the gate accepted after accel_gate_timeout'),
    Field('mag_iron_last_ns', (), 'ns', 'online hard iron: stamp of the last learned sample'),
    Field('mag_iron_samples', (), 'count', 'online hard iron: samples learned'),
    Field('mag_iron_outliers', (), 'count', 'online hard iron: samples not learned (outliers)'),
    Field('mag_iron_observed', (), 'count', 'online hard iron: directions observed at the last '
          'sample (0-3)'),
    Field('mag_iron_realignments', (), 'count',
          'online hard iron: heading and reference realigned after the offset moved'),
    Field('mag_iron_updates', (), 'count', 'online hard iron: times the fit moved the offset'),
])

# ---------------------------------------------------------------------- record

RECORD = Block('RE', np.float64, [
    Field('q', (4,), '', 'attitude [x, y, z, w]'),
    Field('orientation_covariance', (3, 3), 'rad^2', 'attitude error covariance, world axes'),
    Field('attitude_sigma', (3,), 'rad', '2 sqrt(diag P_qe), body axes'),
    Field('trace_P', (), '', 'trace of P'),
    Field('gyro_bias', (3,), 'rad/s', 'gyro bias estimate'),
    Field('accel_bias', (3,), 'm/s^2', 'accelerometer bias estimate'),
    Field('nis_accel', (), '', 'NIS of the last accelerometer update (NaN: none)'),
])
RECORD_Q = Block('RQ', np.float64, [RECORD.fields[0]])  # the tuner's record: q only


def layout_hash():
    """Return a short hash of every block's fields, codes and flags (kernel vs Python)."""
    h = hashlib.sha256()
    for b in (SWITCHES, RULES, PARAMS, COEFFS, STATE_F, STATE_I, RECORD):
        h.update(b.name.encode())
        for f in b.fields:
            h.update(f'{f.name}{f.shape}'.encode())
    h.update(repr((REASONS, sorted(FLAGS.items()), sorted(_SWITCH_CHOICES.items()),
                   IMU, MAG, PLAUSIBLE_GYRO, PLAUSIBLE_ACCEL, PLAUSIBLE_MAG,
                   GAP_MAX_SIGMA)).encode())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------- views


class View:
    """Named views of a block's rows: ``view.q`` is the (M, 4) view of the field ``q``.

    Assigning a field (``view.q = value``) takes a value of the field's shape (given to every
    set) or of shape ``(M,) + shape``.

    :param block: the ``Block``.
    :param array: the (M, block.size) array of that dtype.
    """

    def __init__(self, block, array):
        if array.ndim != 2 or array.shape[1] != block.size or array.dtype != block.dtype:
            raise ValueError(f'{block.name} array must be (M, {block.size}) {block.dtype}, '
                             f'got {array.shape} {array.dtype}')
        object.__setattr__(self, 'block', block)
        object.__setattr__(self, 'array', array)

    def __getattr__(self, name):
        block = self.__dict__['block']
        if name not in block.by_name:
            raise AttributeError(f'{block.name} has no field {name!r}')
        f = block.by_name[name]
        a = self.__dict__['array'][:, block.slice(name)]
        return a.reshape((a.shape[0],) + f.shape) if f.shape else a[:, 0]

    def __setattr__(self, name, value):
        getattr(self, name)  # raises on an unknown name
        block = self.block
        f = block.by_name[name]
        a = self.array[:, block.slice(name)]
        v = np.asarray(value, dtype=block.dtype)
        if v.shape == f.shape:  # one value for every set
            a[...] = v.reshape(1, f.size)
        else:
            a[...] = v.reshape(a.shape[0], f.size)


class State:
    """The complete filter state of ``M`` sets: ``f`` (M, NF) float64, ``i`` (M, NI) int64.

    Fields are read and written by name (``state.q``, ``state.counters``), as views.

    :param m: number of sets.
    """

    def __init__(self, m):
        m = int(m)
        if m < 1:
            raise ValueError(f'the number of sets must be >= 1, got {m}')
        self.f = np.zeros((m, STATE_F.size))
        self.i = np.zeros((m, STATE_I.size), dtype=np.int64)

    @property
    def M(self):  # noqa: N802 (the set count's name in the docs)
        """Return the number of sets."""
        return self.f.shape[0]

    def __getattr__(self, name):
        if name in STATE_F.by_name:
            return getattr(View(STATE_F, self.__dict__['f']), name)
        if name in STATE_I.by_name:
            return getattr(View(STATE_I, self.__dict__['i']), name)
        raise AttributeError(f'the state has no field {name!r}')

    def __setattr__(self, name, value):
        if name in STATE_F.by_name:
            setattr(View(STATE_F, self.f), name, value)
        elif name in STATE_I.by_name:
            setattr(View(STATE_I, self.i), name, value)
        else:
            object.__setattr__(self, name, value)

    def copy(self):
        """Return an independent copy."""
        out = State(self.M)
        out.f[:] = self.f
        out.i[:] = self.i
        return out

    def take(self, index):
        """Return a new state of the sets ``index`` (int array or slice)."""
        f, i = self.f[index], self.i[index]
        out = State(f.shape[0])
        out.f[:] = f
        out.i[:] = i
        return out

    def counter_dict(self, k=0):
        """Return set ``k``'s non-zero counters as ``{reason: count}`` (EstimatorCore form)."""
        c = self.i[k, STATE_I.slice('counters')]
        return {REASONS[j]: int(c[j]) for j in np.flatnonzero(c)}


# ---------------------------------------------------------------------- encoding


def encode_switches(settings, node_settings=None):
    """Return the (NS,) int64 switches of a run.

    :param settings: ``FilterSettings`` (one), or a list of them that must agree on every
        switch.
    :param node_settings: ``NodeSettings`` (``use_message_covariance``), default defaults.
    :raises ValueError: when the sets disagree on a switch.
    """
    settings_list = settings if isinstance(settings, (list, tuple)) else [settings]
    if not settings_list:
        raise ValueError('at least one FilterSettings is needed')
    ns = node_settings if node_settings is not None else NodeSettings()
    out = np.zeros(SWITCHES.size, dtype=np.int64)
    for name in _FILTER_SWITCHES:
        values = {getattr(s, name) for s in settings_list}
        if len(values) != 1:
            raise ValueError(f'{name} must be equal in all sets of a run, got {sorted(values)}')
        v = values.pop()
        choices = _SWITCH_CHOICES.get(name)
        out[SWITCHES.offset[name]] = choices.index(v) if choices else int(bool(v))
    out[SWITCHES.offset['use_message_covariance']] = int(bool(ns.use_message_covariance))
    return out


def encode_rules(node_settings=None):
    """Return the (NR,) float64 input rules of ``NodeSettings`` (default defaults)."""
    ns = node_settings if node_settings is not None else NodeSettings()
    out = np.zeros(RULES.size)
    for name in RULES.names():
        out[RULES.slice(name)] = getattr(ns, name)
    return out


def encode_params(settings_list):
    """Return the (M, NP) float64 numeric parameters of a list of ``FilterSettings``."""
    return np.array([[float(getattr(s, f.name)) for f in PARAMS.fields]
                     for s in settings_list], dtype=np.float64).reshape(-1, PARAMS.size)


def switch(switches, name):
    """Return a switch's value as the setting has it (str choice or bool)."""
    v = int(switches[SWITCHES.offset[name]])
    choices = _SWITCH_CHOICES.get(name)
    return choices[v] if choices else bool(v)


def coefficients(params, switches):
    """Return the (M, NC) float64 coefficients derived from params and switches.

    Computed once here for both backends (so that they agree bit for bit).

    :param params: (M, NP) float64 (``PARAMS``).
    :param switches: (NS,) int64 (``SWITCHES``).
    """
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] != PARAMS.size:
        raise ValueError(f'params must be (M, {PARAMS.size}), got {params.shape}')
    p = View(PARAMS, params)
    up, north, east = (np.array(v) for v in FRAME_AXES[switch(switches, 'world_frame')])
    learn = switch(switches, 'learn_magnetic_reference')
    out = np.zeros((params.shape[0], COEFFS.size))
    co = View(COEFFS, out)
    for k in range(params.shape[0]):
        d = float(p.magnetic_declination[k])
        mag_north = math.cos(d) * north + math.sin(d) * east
        gravity = float(p.gravity[k])
        out[k, COEFFS.slice('up')] = up
        out[k, COEFFS.slice('mag_north')] = mag_north
        out[k, COEFFS.slice('mag_west')] = np.cross(up, mag_north)
        out[k, COEFFS.offset['g_z']] = float((gravity * up)[2])
        gating = (p.mag_norm_tolerance[k] > 0.0 or p.mag_dip_tolerance[k] > 0.0 or (
            p.mag_reference_time_constant[k] > 0.0 and learn))
        out[k, COEFFS.offset['mag_gating']] = 1.0 if gating else 0.0
    co.r_accel = p.accel_noise ** 2
    co.r_mag = p.mag_noise ** 2
    co.r_zero_rate = p.zero_rate_noise ** 2
    co.qg = 0.25 * p.gyro_noise ** 2
    co.qbg = p.gyro_bias_noise ** 2
    co.qba = p.accel_bias_noise ** 2
    co.p0 = np.stack([(0.5 * p.initial_attitude_sigma) ** 2, p.initial_gyro_bias_sigma ** 2,
                      p.initial_accel_bias_sigma ** 2], axis=1)
    return out


# ---------------------------------------------------------------------- header


def _c_name(name):
    return name.upper()


def header():
    """Return the text of ``layout.h`` (C offsets, sizes, codes and the layout hash)."""
    lines = ['/* Generated by `python -m estimator.filter.layout --header`: do not edit. */',
             '#ifndef ESTIMATOR_FILTER_LAYOUT_H', '#define ESTIMATOR_FILTER_LAYOUT_H', '',
             f'#define LAYOUT_HASH "{layout_hash()}"', '']
    for b in (SWITCHES, RULES, PARAMS, COEFFS, STATE_F, STATE_I, RECORD, RECORD_Q):
        lines.append(f'/* {b.name}: {b.dtype} */')
        for f in b.fields:
            unit = f' [{f.unit}]' if f.unit else ''
            lines.append(f'#define {b.name}_{_c_name(f.name)} {b.offset[f.name]}'
                         f'  /* {f.shape} {f.doc}{unit} */'.replace('*/ */', '*/'))
        lines.append(f'#define {b.name}_SIZE {b.size}')
        lines.append('')
    lines.append('/* REASONS */')
    for i, name in enumerate(REASONS):
        lines.append(f'#define RS_{_c_name(name)} {i}')
    lines.append(f'#define N_REASONS {len(REASONS)}')
    lines.append('')
    lines.append('/* switch codes */')
    for name, choices in _SWITCH_CHOICES.items():
        for i, c in enumerate(choices):
            lines.append(f'#define {_c_name(name)}_{_c_name(c)} {i}')
    lines.append('')
    lines.append(f'#define PLAUSIBLE_GYRO {PLAUSIBLE_GYRO!r}')
    lines.append(f'#define PLAUSIBLE_ACCEL {PLAUSIBLE_ACCEL!r}')
    lines.append(f'#define PLAUSIBLE_MAG {PLAUSIBLE_MAG!r}')
    lines.append(f'#define GAP_MAX_SIGMA {GAP_MAX_SIGMA!r}')
    lines.append(f'#define EV_IMU {IMU}')
    lines.append(f'#define EV_MAG {MAG}')
    for name, bit in FLAGS.items():
        lines.append(f'#define FLAG_{name} {bit}')
    lines += ['', '#endif', '']
    return '\n'.join(lines)


def main(argv=None):
    """Print ``layout.h`` (``--header``) or a summary of the layout."""
    argv = sys.argv[1:] if argv is None else argv
    if argv == ['--header']:
        sys.stdout.write(header())
        return 0
    if argv:
        sys.stderr.write('usage: python -m estimator.filter.layout [--header]\n')
        return 2
    for b in (SWITCHES, RULES, PARAMS, COEFFS, STATE_F, STATE_I, RECORD):
        print(f'{b.name} ({b.size} {b.dtype}): ' + ', '.join(b.names()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
