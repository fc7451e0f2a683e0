"""The published covariance's factors (issue 17): ``published_*_variance_scale``.

The kernel writes the same scaled ``orientation_covariance`` as the numpy reference; the
filter's own state (q, P, biases) does not depend on the factors; on simulated data whose
noise the filter overstates by a common factor ``k`` (every noise and prior times ``k``: the
gains are those of the true model, P is ``k^2`` too large) the factors ``1 / k^2`` make the
NEES consistent again; through a disturbed-magnetometer episode the published heading
variance grows while the samples are rejected and the NEES is not overconfident.
"""

import math

import numpy as np
import pytest
from reference_cases import events, motion
from reference_compare import arrays, KERNEL
from test_honesty import _model_draw

from estimator import metrics
from estimator import replay
from estimator import simulate
from estimator.core import EstimatorCore
from estimator.filter import layout, reference as ref
from estimator.filter.kernel import Events, KernelFilter
from estimator.settings import FilterSettings, NodeSettings

needs_kernel = pytest.mark.skipif(KERNEL is None, reason='the kernel is not built')
OCOV = layout.RECORD.slice('orientation_covariance')

SETTINGS = [  # the switches are common to the sets of a run
    FilterSettings(published_tilt_variance_scale=0.2, published_heading_variance_scale=0.6),
    FilterSettings(published_tilt_variance_scale=3.0),
    FilterSettings(published_heading_variance_scale=1e-3, accel_lowpass_time_constant=0.3),
    FilterSettings(),
]


def _records(impl, settings, msgs):
    """Return the record (R, M, NREC) and the final state of ``msgs`` run by ``impl``."""
    sw, ru, pa, co, st = arrays(settings, NodeSettings())
    impl.reset(sw, ru, pa, co, st.f, st.i)
    ev = events(msgs)
    n, m = len(msgs), len(settings)
    index = np.full(n, -1, dtype=np.int64)
    imu = np.flatnonzero(ev[0] == layout.IMU)
    index[imu] = np.arange(len(imu))
    rec = np.zeros((len(imu), m, layout.RECORD.size))
    reasons = np.zeros((n, m), dtype=np.int16)
    impl.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, index, rec, 0)
    return rec, st


@needs_kernel
def test_kernel_writes_the_reference_scaled_covariance():
    msgs = motion(300, seed=17)
    r_rec, r_st = _records(ref, SETTINGS, msgs)
    k_rec, k_st = _records(KERNEL, SETTINGS, msgs)
    ok = np.isfinite(r_rec[:, :, 0])
    assert np.array_equal(ok, np.isfinite(k_rec[:, :, 0])) and ok.sum() > 200
    np.testing.assert_allclose(k_rec[ok], r_rec[ok], rtol=1e-10, atol=1e-15)
    # The factors change the record only: the filter's states are the same for all sets
    # whose other settings agree (0, 1 and 3), and their covariances are the scaled one.
    f = k_st.f
    np.testing.assert_array_equal(f[0], f[3])
    np.testing.assert_array_equal(f[1], f[3])
    c = k_rec[:, :, OCOV].reshape(-1, len(SETTINGS), 3, 3)[ok[:, 0]]
    d = np.sqrt(np.array([0.2, 0.2, 0.6]))
    np.testing.assert_allclose(c[:, 0], c[:, 3] * np.outer(d, d), rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(c[:, 1, :2, :2], 3.0 * c[:, 3, :2, :2], rtol=1e-12)
    np.testing.assert_allclose(c[:, 1, 2, 2], c[:, 3, 2, 2], rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(c[:, 0]) > 0.0)


def test_factors_of_one_and_bad_factors():
    fs = FilterSettings()
    assert fs.published_tilt_variance_scale == 1.0 == fs.published_heading_variance_scale
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match='published_tilt_variance_scale'):
            FilterSettings(published_tilt_variance_scale=bad)
        with pytest.raises(ValueError, match='published_heading_variance_scale'):
            FilterSettings(published_heading_variance_scale=bad)


# The seed motion with the noise the defaults model (test_honesty's ensemble and its draw,
# fewer runs).
MC_RUNS = 30
MC_DURATION_S = 100.0
# Every noise density and prior of the filter times K: the gains are unchanged, P is K^2 x.
K = 3.0
SCALED = ('gyro_noise', 'gyro_bias_noise', 'accel_noise', 'accel_bias_noise', 'mag_noise',
          'initial_attitude_sigma', 'initial_heading_sigma', 'initial_gyro_bias_sigma',
          'initial_accel_bias_sigma')


def _run(fs, kinds, stamps, values):
    return KernelFilter(fs).run(Events.from_arrays(kinds, stamps, values),
                                record='imu').record[:, 0]


def test_factors_undo_a_common_overstatement_of_the_noise():
    """Mean NEES 3 again with the factors 1 / K^2; K^2 too small without them."""
    sc = simulate.seed_scenario(seed=0, duration=MC_DURATION_S)
    model = FilterSettings(world_frame='nwu')
    over = model.replaced(**{name: K * getattr(model, name) for name in SCALED})
    # The NIS gate is a threshold on the NIS, which the overstatement divides by K^2.
    over = over.replaced(accel_nis_gate=model.accel_nis_gate / K ** 2)
    fixed = over.replaced(published_tilt_variance_scale=1.0 / K ** 2,
                          published_heading_variance_scale=1.0 / K ** 2)
    n = len(sc.stamps_ns)
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    stamps = np.repeat(sc.stamps_ns, 2)
    warm = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9 >= replay.NEES_WARMUP_S
    rng = np.random.default_rng(23)
    totals = {'model': {}, 'over': {}, 'fixed': {}}
    for _ in range(MC_RUNS):
        gyro, accel, mag = _model_draw(sc, model, rng)
        values = np.zeros((2 * n, 6))
        values[0::2, 0:3], values[0::2, 3:6], values[1::2, 0:3] = gyro, accel, mag
        recs = {name: _run(fs, kinds, stamps, values)
                for name, fs in (('model', model), ('over', over), ('fixed', fixed))}
        q = recs['over'][:, layout.RECORD.slice('q')]
        np.testing.assert_allclose(q, recs['fixed'][:, layout.RECORD.slice('q')], atol=0.0)
        np.testing.assert_allclose(q, recs['model'][:, layout.RECORD.slice('q')], atol=1e-9)
        for name, rec in recs.items():
            cov = rec[warm, OCOV].reshape(-1, 3, 3)
            metrics.add_nees_sums(totals[name], metrics.nees_sums(
                metrics.rotation_error_world(q[warm], sc.q_true[warm]), cov))
    s = {name: metrics.nees_summary(t) for name, t in totals.items()}
    model_nees = s['model']['attitude']['mean_nees']
    assert s['fixed']['attitude']['mean_nees'] == pytest.approx(model_nees, rel=1e-6)
    # The model's own consistency is test_honesty's (60 runs: 3.1); 30 runs scatter more.
    assert s['fixed']['attitude']['mean_nees'] == pytest.approx(3.0, rel=0.3), s
    assert s['fixed']['attitude']['inside_band'] >= 0.9, s
    assert s['over']['attitude']['mean_nees'] == pytest.approx(model_nees / K ** 2, rel=1e-6)
    assert s['over']['attitude']['inside_band'] < 0.7, s


def _disturbed(fs, seed):
    """Return the seed motion's data with a magnet near the sensor over 50-54 s.

    The magnet adds 60 % of the field's strength along body x (the norm gate rejects it);
    the noise and biases are drawn as ``fs`` models them.
    """
    sc = simulate.seed_scenario(seed=0, duration=54.0)
    gyro, accel, mag = _model_draw(sc, fs, np.random.default_rng(seed))
    t = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9
    episode = t >= 50.0
    mag[episode, 0] += 0.6 * np.linalg.norm(sc.m)
    n = len(sc.stamps_ns)
    values = np.zeros((2 * n, 6))
    values[0::2, 0:3], values[0::2, 3:6], values[1::2, 0:3] = gyro, accel, mag
    kinds = np.tile(np.array([layout.IMU, layout.MAG], dtype=np.int8), n)
    return sc, kinds, np.repeat(sc.stamps_ns, 2), values, t, episode


def test_a_disturbed_magnetometer_does_not_make_the_published_heading_overconfident():
    """The overstated filter with the factors through 4 s of a rejected magnetometer."""
    model = FilterSettings(world_frame='nwu', mag_norm_tolerance=0.1, mag_dip_tolerance=0.2,
                           mag_rejected_heading_noise=0.002)
    over = model.replaced(**{name: K * getattr(model, name) for name in SCALED},
                          accel_nis_gate=model.accel_nis_gate / K ** 2,
                          mag_rejected_heading_noise=K * model.mag_rejected_heading_noise)
    fixed = over.replaced(published_tilt_variance_scale=1.0 / K ** 2,
                          published_heading_variance_scale=1.0 / K ** 2)
    total, grown = {}, []
    for seed in range(8):
        sc, kinds, stamps, values, t, episode = _disturbed(model, seed)
        rec = _run(fixed, kinds, stamps, values)
        plain = _run(over, kinds, stamps, values)
        q = rec[:, layout.RECORD.slice('q')]
        np.testing.assert_array_equal(q, plain[:, layout.RECORD.slice('q')])
        cov = rec[:, OCOV].reshape(-1, 3, 3)
        np.testing.assert_allclose(cov[:, 2, 2], plain[:, OCOV][:, 8] / K ** 2, rtol=1e-12)
        before = (t >= 40.0) & (t < 50.0)
        grown.append(cov[episode, 2, 2][-1] / np.mean(cov[before, 2, 2]))
        metrics.add_nees_sums(total, metrics.nees_sums(
            metrics.rotation_error_world(q[episode], sc.q_true[episode]), cov[episode]))
    # The heading variance grows through the episode (the samples are rejected) ...
    assert min(grown) > 4.0, grown
    # ... and the published variance keeps up with the error: not overconfident.
    s = metrics.nees_summary(total)['heading']
    assert s['inside_band'] >= 0.9, s
    assert s['mean_nees'] < 1.5 and s['trace_ratio'] < 1.5, s


@pytest.mark.parametrize('backend', ['kernel', 'reference'])
def test_the_core_publishes_the_scaled_covariance_and_its_heading_sigma(backend):
    """``EstimatorCore``'s estimate and ``heading_sigma_deg`` carry the factors."""
    if backend == 'kernel' and KERNEL is None:
        pytest.skip('the kernel is not built')
    fs = FilterSettings(published_tilt_variance_scale=0.25, published_heading_variance_scale=4.0)
    cores = {name: EstimatorCore(s, backend=backend) for name, s in
             (('scaled', fs), ('plain', FilterSettings()))}
    views = {}
    for name, core in cores.items():
        for k in range(50):
            t = 1_000_000_000 + k * 10_000_000
            assert core.step_imu(t, (0.01, -0.02, 0.03), (0.3, -0.2, 9.8), None, None) or k == 0
        views[name] = np.array(core.orientation_covariance_view).reshape(3, 3)
    d = np.sqrt(np.array([0.25, 0.25, 4.0]))
    np.testing.assert_allclose(views['scaled'], views['plain'] * np.outer(d, d), rtol=1e-12)
    sig = {name: core.heading_sigma_deg() for name, core in cores.items()}
    assert sig['scaled'] == pytest.approx(2.0 * sig['plain'], rel=1e-9)
    assert sig['scaled'] == pytest.approx(math.degrees(math.sqrt(views['scaled'][2, 2])),
                                          rel=1e-9)
