"""Static magnetometer calibration: the rules, ``estimator calibrate-mag`` and the simulator.

The calibration ``m = S (m_raw - b)`` (``mag_hard_iron``, ``mag_soft_iron``) is an input rule
of the kernel and its reference, so the node (``EstimatorCore`` message by message), the replay
(``EstimatorCore.run_events``) and the tuner (``KernelFilter`` on the bag's events) apply it
alike; the default (zero, identity) is skipped, so the default path is unchanged.
"""

import json

from conftest import BAGS_DIR
import numpy as np
import pytest
from reference_cases import events as case_events, messy, motion
from reference_compare import arrays, check_states

from estimator import calibrate_mag, cli, replay, simulate, tune
from estimator.core import EstimatorCore
from estimator.filter import _kernel as KERNEL, layout, reference as ref
from estimator.filter.kernel import KernelFilter
from estimator.params import load_settings
from estimator.quaternion import rotation_matrix
from estimator.settings import FilterSettings, NodeSettings

# The distortion of the simulated sensor: m_raw = W m + h (W symmetric, so that an ellipsoid
# fit can undo it without a leftover rotation).
HARD_IRON_UT = (20.0, -10.0, 8.0)
SOFT_IRON = (1.15, 0.08, -0.04, 0.08, 0.9, 0.05, -0.04, 0.05, 1.05)
CALIBRATION = dict(mag_hard_iron=(1.0e-5, -2.0e-5, 3.0e-6),
                   mag_soft_iron=(1.1, 0.05, 0.0, 0.05, 0.9, 0.02, 0.0, 0.02, 1.0))


def _run(backend, settings_list, ns, ev):
    """Run events through a backend from reset; return ``(state, reasons, record)``."""
    sw, ru, pa, co, st = arrays(settings_list, ns)
    backend.reset(sw, ru, pa, co, st.f, st.i)
    n = len(ev[0])
    imu = ev[0] == layout.IMU
    rindex = np.where(imu, np.cumsum(imu) - 1, -1).astype(np.int64)
    reasons = np.zeros((n, len(settings_list)), dtype=np.int16)
    record = np.zeros((int(imu.sum()), len(settings_list), layout.RECORD.size))
    backend.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, rindex, record, 0)
    return st, reasons, record


def _precalibrated(ev, b, s):
    """Return events whose magnetometer rows (and covariances) are calibrated beforehand.

    Written as the kernel computes it (each product and sum in the same order), so that a
    run on them must equal the run with the calibration rules bit for bit.
    """
    kinds, stamps, values, flags, covs = (np.array(a, copy=True) if a is not None else None
                                          for a in ev)
    mag = kinds == layout.MAG
    d = values[mag, 0:3] - np.asarray(b)
    s = np.asarray(s).reshape(3, 3)
    with np.errstate(invalid='ignore'):  # the NaN samples of a messy recording stay NaN
        values[mag, 0:3] = np.stack([s[i, 0] * d[:, 0] + s[i, 1] * d[:, 1]
                                     + s[i, 2] * d[:, 2] for i in range(3)], axis=1)
    if covs is not None:
        c = covs[mag].reshape(-1, 3, 3)
        sc = np.stack([np.stack([s[i, 0] * c[:, 0, j] + s[i, 1] * c[:, 1, j]
                                 + s[i, 2] * c[:, 2, j] for j in range(3)], axis=1)
                       for i in range(3)], axis=1)
        out = np.stack([np.stack([sc[:, i, 0] * s[j, 0] + sc[:, i, 1] * s[j, 1]
                                  + sc[:, i, 2] * s[j, 2] for j in range(3)], axis=1)
                        for i in range(3)], axis=1)
        given = (flags[mag] & layout.FLAG_COV_GIVEN) != 0
        cm = covs[mag]
        cm[given] = out.reshape(-1, 9)[given]
        covs[mag] = cm
    return kinds, stamps, values, flags, covs


# --- the rule in the kernel and the reference -------------------------------------------------

@pytest.mark.parametrize('backend', [ref, KERNEL], ids=['reference', 'kernel'])
def test_calibration_rule_is_the_samples_calibrated_before_the_filter(backend):
    """Raw samples with the rules = pre-calibrated samples (and covariances) without, bitwise."""
    ns = NodeSettings(use_message_covariance=True, **CALIBRATION)
    fs = [FilterSettings(mag_norm_tolerance=0.05, mag_dip_tolerance=0.1)]
    ev = case_events(messy(motion(300, seed=5)))
    assert np.any(ev[3][ev[0] == layout.MAG] & layout.FLAG_COV_GIVEN)  # covariances used
    st, reasons, record = _run(backend, fs, ns, ev)
    pre = _precalibrated(ev, ns.mag_hard_iron, ns.mag_soft_iron)
    st0, reasons0, record0 = _run(backend, fs, NodeSettings(use_message_covariance=True), pre)
    assert np.array_equal(reasons, reasons0)
    assert np.array_equal(record, record0, equal_nan=True)
    assert np.array_equal(st.f, st0.f, equal_nan=True) and np.array_equal(st.i, st0.i)
    # ...and the calibration changed the run (it is not skipped).
    st1, _, record1 = _run(backend, fs, NodeSettings(use_message_covariance=True), ev)
    assert not np.array_equal(record, record1, equal_nan=True)


@pytest.mark.parametrize('backend', [ref, KERNEL], ids=['reference', 'kernel'])
def test_default_calibration_leaves_the_run_bit_for_bit_unchanged(backend):
    """Zero / identity (also written -0.0, as a parameter file may) is the uncalibrated run."""
    ev = case_events(messy(motion(300, seed=3)))
    fs = [FilterSettings(mag_norm_tolerance=0.05)]
    base = _run(backend, fs, NodeSettings(use_message_covariance=True), ev)
    ident = NodeSettings(use_message_covariance=True, mag_hard_iron=(-0.0, 0.0, -0.0),
                         mag_soft_iron=(1, -0.0, 0, 0, 1, 0, 0, 0, 1))
    same = _run(backend, fs, ident, ev)
    pre = _run(backend, fs, NodeSettings(use_message_covariance=True),
               _precalibrated(ev, ident.mag_hard_iron, ident.mag_soft_iron))
    for other in (same, pre):
        assert np.array_equal(base[1], other[1])
        assert np.array_equal(base[2], other[2], equal_nan=True)
        assert np.array_equal(base[0].f, other[0].f, equal_nan=True)
    assert not ref.mag_calibration_on(np.array(ident.mag_hard_iron),
                                      np.array(ident.mag_soft_iron).reshape(3, 3))


def test_kernel_equals_the_reference_with_a_calibration():
    ns = NodeSettings(use_message_covariance=True, **CALIBRATION)
    fs = [FilterSettings(mag_norm_tolerance=0.05, mag_reference_time_constant=2.0),
          FilterSettings(mag_dip_tolerance=0.05)]
    ev = case_events(messy(motion(300, seed=9)))
    r, k = _run(ref, fs, ns, ev), _run(KERNEL, fs, ns, ev)
    assert np.array_equal(r[1], k[1])
    check_states(r[0].f, r[0].i, k[0].f, k[0].i, 'calibrated')


# --- node, replay and tuner -------------------------------------------------------------------

def test_node_replay_and_tuner_apply_the_calibration_alike():
    bag = BAGS_DIR / 'auv_waves'
    fs, ns = load_settings([], [f'{k}:={list(v)}' for k, v in CALIBRATION.items()])
    assert ns.mag_soft_iron == CALIBRATION['mag_soft_iron']
    rep = replay.replay_bag(bag, None, fs, ns)
    plain = replay.replay_bag(bag, None, fs, NodeSettings())
    assert not np.allclose(rep.q, plain.q, atol=1e-3)  # the calibration matters here
    # The node: EstimatorCore message by message, as its subscriptions call it.
    core = EstimatorCore(fs, ns)
    q_node = []
    for _, kind, msg in replay.load_inputs(bag).events:
        est = core.on_imu(msg) if kind == 0 else core.on_mag(msg)
        if est is not None:
            q_node.append(est.orientation)
    assert np.array_equal(np.array(q_node), rep.q)
    assert core.counters == rep.counters
    # The tuner: the bag's kernel events with the node settings of the run.
    tb = tune.prepare_bag(bag, ns)
    res = KernelFilter([fs], tb.node_settings).run(tb.events, record=tb.record_events,
                                                   record_mode='q')
    rows = np.searchsorted(rep.stamps_ns, tb.events.stamps[tb.record_events])
    assert np.array_equal(res.record[:, 0, :], rep.q[rows])


def test_core_rejects_bad_calibration_values_with_a_reason():
    core = EstimatorCore()
    cases = [({'mag_hard_iron': [1e-6, 2e-6]}, 'mag_hard_iron must be a list of 3'),
             ({'mag_hard_iron': [float('nan'), 0.0, 0.0]}, 'mag_hard_iron must be finite'),
             ({'mag_hard_iron': [2.0, 0.0, 0.0]}, r'mag_hard_iron: every value must be in'),
             ({'mag_soft_iron': [1.0] * 8}, 'mag_soft_iron must be a list of 9'),
             ({'mag_soft_iron': [1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0]},
              'mag_soft_iron must be non-singular'),
             ({'mag_soft_iron': [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1e-4]}, 'condition number'),
             ({'mag_soft_iron': [1.0, 0, 0, 0, float('inf'), 0, 0, 0, 1.0]}, 'finite')]
    for change, why in cases:
        ok, reason = core.set_parameters(change)
        assert not ok and why in reason, (change, reason)
    assert core.node_settings == NodeSettings()
    ok, reason = core.set_parameters(dict(CALIBRATION))
    assert ok and reason == ''
    assert core.filter._kf.rules[layout.RULES.slice('mag_soft_iron')].tolist() == \
        list(CALIBRATION['mag_soft_iron'])


@pytest.mark.ros
def test_node_parameter_callback_rejects_bad_calibration_with_a_reason():
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from estimator.node import node_class

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = node_class()(context=ctx, parameter_overrides=[
            Parameter('mag_hard_iron', value=[0, 0, 1])])  # integers are taken as doubles
        try:
            assert list(node.get_parameter('mag_hard_iron').value) == [0.0, 0.0, 1.0]
            assert node.core.node_settings.mag_hard_iron == (0.0, 0.0, 1.0)
            bad = [('mag_soft_iron', [0.0] * 9, 'non-singular'),
                   ('mag_soft_iron', [1.0, 0.0, 0.0], 'list of 9'),
                   ('mag_hard_iron', [float('nan'), 0.0, 0.0], 'finite')]
            for name, value, why in bad:
                result = node.set_parameters([Parameter(name, value=value)])[0]
                assert not result.successful and why in result.reason, result.reason
            assert node.core.node_settings.mag_soft_iron == NodeSettings().mag_soft_iron
            ok = node.set_parameters([Parameter('mag_soft_iron',
                                                value=list(CALIBRATION['mag_soft_iron']))])[0]
            assert ok.successful, ok.reason
            assert node.core.node_settings.mag_soft_iron == CALIBRATION['mag_soft_iron']
            d = node.describe_parameter('mag_soft_iron')
            assert d.type == Parameter.Type.DOUBLE_ARRAY.value and 'soft-iron' in d.description
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


# --- the fit and the command ------------------------------------------------------------------

def _expected_soft_iron():
    """Return W^-1 scaled to determinant 1 (what the fit should find)."""
    inv = np.linalg.inv(np.array(SOFT_IRON).reshape(3, 3))
    return inv / np.cbrt(np.linalg.det(inv))


def test_fit_recovers_a_hard_and_soft_iron_from_random_orientations():
    rng = np.random.default_rng(1)
    field = np.array([20e-6, 0.0, -45e-6])
    q = rng.normal(size=(3000, 4))
    m = rotation_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)) @ field
    m += rng.normal(0.0, 0.3e-6, size=m.shape)
    w = np.array(SOFT_IRON).reshape(3, 3)
    h = np.array(HARD_IRON_UT) * 1e-6
    fit = calibrate_mag.fit_ellipsoid(m @ w.T + h)
    f = np.linalg.norm(field)
    assert np.linalg.norm(fit.hard_iron - h) < 0.005 * f
    assert np.max(np.abs(fit.soft_iron - _expected_soft_iron())) < 0.005
    assert abs(fit.field_strength - f * np.cbrt(np.linalg.det(w))) < 0.005 * f
    assert fit.coverage > 0.95 and fit.residual_rms < 0.02 * f
    assert np.allclose(fit.soft_iron, fit.soft_iron.T, rtol=0, atol=0)


@pytest.fixture(scope='module')
def distorted(tmp_path_factory):
    """Return a seed scenario bag with the static iron, its calibration file and report."""
    d = tmp_path_factory.mktemp('calibration')
    bag, out, png = d / 'distorted', d / 'mag.yaml', d / 'mag.png'
    argv = ['simulate', 'seed', '-o', str(bag), '--hard-iron', *map(str, HARD_IRON_UT),
            '--soft-iron', *map(str, SOFT_IRON)]
    assert cli.main(argv) == 0
    assert cli.main(['calibrate-mag', str(bag), '--out', str(out), '--plot', str(png)]) == 0
    return bag, out, png


def test_calibrate_mag_recovers_the_simulated_iron_and_writes_a_file_and_plot(distorted):
    bag, out, png = distorted
    values = load_settings([out])[1]
    b = np.array(values.mag_hard_iron)
    s = np.array(values.mag_soft_iron).reshape(3, 3)
    field = 50e-6  # the seed scenario's field, about 50 uT
    assert np.linalg.norm(b - np.array(HARD_IRON_UT) * 1e-6) < 0.02 * field
    expected = _expected_soft_iron()
    assert np.max(np.abs(s - expected)) < 0.02 * np.max(np.abs(expected))
    text = out.read_text()
    assert text.splitlines()[-4:-2] == ['/**:', '  ros__parameters:'] and 'coverage' in text
    assert png.stat().st_size > 10000 and png.read_bytes()[:4] == b'\x89PNG'


def _heading_rmse(capsys, argv):
    capsys.readouterr()
    assert cli.main(argv + ['--json']) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])['metrics'][
        'heading_rmse_deg']


def test_written_file_is_accepted_by_replay_and_improves_the_heading(distorted, capsys):
    bag, out, _ = distorted
    raw = _heading_rmse(capsys, ['replay', str(bag)])
    calibrated = _heading_rmse(capsys, ['replay', str(bag), '--params-file', str(out)])
    # Measured: 16.9 deg uncalibrated, 0.79 deg calibrated (0.38 deg without the iron).
    assert calibrated < 2.0 < 10.0 < raw


def test_calibrate_mag_refuses_a_recording_without_rotation(tmp_path, capsys):
    """The AUV scenario turns about the vertical and rolls a little: too few directions."""
    bag = tmp_path / 'auv'
    assert cli.main(['simulate', 'auv', '-o', str(bag), '--duration', '30']) == 0
    capsys.readouterr()
    out = tmp_path / 'mag.yaml'
    assert cli.main(['calibrate-mag', str(bag), '--out', str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # (Its small turns fit a small ellipsoid inside the cloud of samples: refused as such.)
    assert len(err) == 1 and err[0].startswith('estimator calibrate-mag: error: no consistent '
                                               'ellipsoid') and 'too little rotation' in err[0]
    assert not out.exists()


@pytest.mark.parametrize('samples, why', [
    (np.tile([2e-5, 0.0, -4e-5], (500, 1)), 'all equal: no rotation'),
    (np.zeros((10, 3)), 'at least 50 are needed'),
])
def test_fit_refuses_degenerate_samples(samples, why):
    with pytest.raises(calibrate_mag.CalibrationError, match=why):
        calibrate_mag.fit_ellipsoid(samples)


@pytest.mark.parametrize('duration, refused', [(105.0, True), (135.0, False)])
def test_coverage_needs_turns_about_three_axes(duration, refused):
    """The seed scenario turns about x (50-70 s), y (80-100 s), z (110-130 s)."""
    sc = simulate.static_iron(simulate.seed_scenario(duration=duration),
                              np.array(HARD_IRON_UT) * 1e-6, SOFT_IRON)
    if refused:  # two rings: a one-parameter family of quadrics fits them
        with pytest.raises(calibrate_mag.CalibrationError, match=r'covers 3\d % of the'):
            calibrate_mag.fit_ellipsoid(sc.mag)
    else:
        fit = calibrate_mag.fit_ellipsoid(sc.mag)
        assert np.linalg.norm(fit.hard_iron - np.array(HARD_IRON_UT) * 1e-6) < 1e-6
        assert fit.coverage >= calibrate_mag.MIN_COVERAGE


def test_fit_refuses_samples_in_a_plane():
    t = np.linspace(0.0, 20.0 * np.pi, 2000)
    m = 45e-6 * np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1)
    m += np.random.default_rng(0).normal(0.0, 1e-9, size=m.shape)
    with pytest.raises(calibrate_mag.CalibrationError,
                       match='ill-conditioned|not an ellipsoid|covers'):
        calibrate_mag.fit_ellipsoid(m)


def test_calibrate_mag_reports_a_missing_topic_on_one_line(capsys):
    assert cli.main(['calibrate-mag', str(BAGS_DIR / 'auv_waves'), '--topic', '/nope']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'no sensor_msgs/MagneticField topic /nope' in err[0]


def test_static_iron_of_the_simulator():
    sc = simulate.auv_scenario(duration=5.0)
    h = np.array([1e-6, 2e-6, 3e-6])
    out = simulate.static_iron(sc, h, SOFT_IRON)
    assert np.allclose(out.mag, sc.mag @ np.array(SOFT_IRON).reshape(3, 3).T + h)
    assert out.params['mag_hard_iron_t'] == h.tolist()
    assert np.array_equal(out.gyro, sc.gyro) and np.array_equal(out.q_true, sc.q_true)
    for bad in (dict(hard_iron=(1.0, 2.0)), dict(soft_iron=[0.0] * 9),
                dict(soft_iron=[1.0, 0, 0, 0, np.nan, 0, 0, 0, 1.0])):
        with pytest.raises(ValueError):
            simulate.static_iron(sc, **bad)
