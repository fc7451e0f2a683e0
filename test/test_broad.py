"""BROAD trials replayed with config/broad.yaml, scored by BROAD's rule (9D and 6D).

The bounds are the measured RMSEs (README "Accuracy") plus a small margin; one settings file
for all trials, 6D = the same file with ``use_mag: false`` (heading-aligned score). The trials
go through the default (streamed) replay, whose scores are computed over chunks; they must
equal the whole-array computation of ``scoring_reference``.
"""

import json
from multiprocessing import get_context

from conftest import BROAD_DIR, CONFIG_DIR
import pytest
from scoring_reference import assert_scores_close, reference_scores

from estimator.params import load_settings
from estimator.replay import replay_bag, sidecar_path

pytestmark = pytest.mark.slow

# Measured with config/broad.yaml through the replay path (deg) on the ten trials of
# ../shared/data/broad (2026-12-17); the bound is this plus max(MARGIN_DEG, 3 %).
# Means over the ten: 9D 1.387 (VQF 2.52; 2.964 before issue 13's new-field rule replaced the
# 20-s disturbance timeout and issue 17's accelerometer model, 1.603 before issue 17's
# gyro_rate_noise, 1.475 before its gyro_delay and accel_delay, 1.394 before the gyro scale
# calibration), 6D 2.111 (VQF 2.58; 2.587 before issue 17's accel_noise 3 +
# accel_external_gain 0.5, 2.568 before gyro_rate_noise, 2.532 before the delays, 2.389
# before gyro_scale_x / gyro_scale_z 1.0005).
MEASURED_DEG = {
    '02_undisturbed_slow_rotation_B': {'9D': 1.121, '6D': 0.440},
    '04_undisturbed_slow_rotation_with_breaks_A': {'9D': 0.881, '6D': 3.332},
    '07_undisturbed_fast_rotation_B': {'9D': 1.292, '6D': 1.102},
    '08_undisturbed_fast_rotation_with_breaks_A': {'9D': 2.051, '6D': 6.336},
    '10_undisturbed_slow_translation_A': {'9D': 0.950, '6D': 0.609},
    '15_undisturbed_fast_translation_A': {'9D': 0.670, '6D': 1.316},
    '24_disturbed_tapping_A': {'9D': 0.944, '6D': 0.628},
    '26_disturbed_phone_vibration_A': {'9D': 1.633, '6D': 0.935},
    '30_disturbed_stationary_magnet_C': {'9D': 2.476, '6D': 4.378},
    '32_disturbed_attached_magnet_1cm': {'9D': 1.855, '6D': 2.038},
}
MARGIN_DEG = 0.1


def _trials():
    """Return the trials the data folder's index lists ([] without the folder)."""
    index = BROAD_DIR / 'index.json'
    if not index.exists():
        return []
    return [t['trial'] for t in json.loads(index.read_text())['trials']]


def _score_trial(trial):
    """Replay one trial in 9D and 6D; return {mode: (rmse, scored, missing, estimates, ...)}.

    The tuple ends with the replay's ``(metrics, broad)`` and their whole-array reference.
    """
    bag = BROAD_DIR / trial
    sidecar = sidecar_path(bag)
    out = {}
    for mode, overrides in (('9D', []), ('6D', ['use_mag:=false'])):
        fs, ns = load_settings(CONFIG_DIR / 'broad.yaml', overrides)
        r = replay_bag(bag, None, fs, ns, sidecar=sidecar)
        out[mode] = (r.broad['rmse_deg'], r.broad['scored'], r.broad['missing'],
                     r.n_estimates, r.imu_count, r.broad['mode'], (r.metrics, r.broad),
                     reference_scores(r, sidecar))
    return trial, out


@pytest.fixture(scope='module')
def broad_results():
    if not (BROAD_DIR / 'index.json').exists():
        pytest.skip(f'BROAD data not found at {BROAD_DIR} (shared/data/broad beside the '
                    'repository); skipping the BROAD accuracy test')
    with get_context('fork').Pool(2) as pool:
        return dict(pool.map(_score_trial, _trials()))


@pytest.mark.parametrize('mode', ['9D', '6D'])
@pytest.mark.parametrize('trial', sorted(MEASURED_DEG))
def test_broad_trial_rmse_within_measured_bound(broad_results, trial, mode):
    if trial not in broad_results:
        pytest.skip(f'{trial} is not in {BROAD_DIR}')
    rmse, scored, missing, estimates, imu_count, scored_mode = broad_results[trial][mode][:6]
    sidecar = json.loads(sidecar_path(BROAD_DIR / trial).read_text())
    assert scored_mode == mode
    assert estimates == imu_count == sidecar['samples']  # one estimate per IMU message
    assert missing == 0 and scored == sidecar['scored_samples']
    measured = MEASURED_DEG[trial][mode]
    bound = measured + max(MARGIN_DEG, 0.03 * measured)
    assert rmse <= bound, f'{trial} {mode}: RMSE {rmse:.3f} deg > bound {bound:.3f}'


@pytest.mark.parametrize('mode', ['9D', '6D'])
@pytest.mark.parametrize('trial', sorted(MEASURED_DEG))
def test_broad_trial_scores_equal_the_whole_array_computation(broad_results, trial, mode):
    if trial not in broad_results:
        pytest.skip(f'{trial} is not in {BROAD_DIR}')
    (got_metrics, got_broad), (want_metrics, want_broad) = broad_results[trial][mode][6:]
    assert_scores_close(got_broad, want_broad)
    assert_scores_close(got_metrics, want_metrics)
    assert (got_broad['heading_offset_deg'] != 0.0) == (mode == '6D')


def test_broad_every_listed_trial_has_a_measured_bound(broad_results):
    # The test follows the data: a trial added to the folder without a measurement here
    # fails instead of being left out of the bounds.
    assert sorted(broad_results) == sorted(_trials())
    missing = sorted(set(broad_results) - set(MEASURED_DEG))
    assert not missing, f'no measured bound for {missing}: measure them and add them here'
    assert set(broad_results) <= set(VQF_DEG)


def test_broad_mean_within_measured_bound(broad_results):
    trials = sorted(broad_results)  # the mean over what the index lists
    for mode in ('9D', '6D'):
        mean = sum(broad_results[t][mode][0] for t in trials) / len(trials)
        measured = sum(MEASURED_DEG[t][mode] for t in trials) / len(trials)
        bound = measured + max(0.05, 0.02 * measured)
        assert mean <= bound, f'{mode} mean {mean:.3f} deg > {bound:.3f}'


# VQF 2.1.2 with its defaults under the same rule (README of the BROAD bags), deg.
VQF_DEG = {
    '02_undisturbed_slow_rotation_B': {'9D': 1.38, '6D': 0.63},
    '04_undisturbed_slow_rotation_with_breaks_A': {'9D': 1.07, '6D': 3.92},
    '07_undisturbed_fast_rotation_B': {'9D': 1.75, '6D': 1.55},
    '08_undisturbed_fast_rotation_with_breaks_A': {'9D': 3.34, '6D': 7.92},
    '10_undisturbed_slow_translation_A': {'9D': 1.80, '6D': 1.06},
    '15_undisturbed_fast_translation_A': {'9D': 2.31, '6D': 1.51},
    '24_disturbed_tapping_A': {'9D': 1.55, '6D': 0.84},
    '26_disturbed_phone_vibration_A': {'9D': 1.75, '6D': 1.06},
    '30_disturbed_stationary_magnet_C': {'9D': 2.57, '6D': 5.21},
    '32_disturbed_attached_magnet_1cm': {'9D': 7.67, '6D': 2.09},
}


# The goal (issue 13): a mean below VQF's over the trials, in 9D and in 6D, with one settings
# file: 9D 1.387 against 2.52 (issue 13's new-field rule), 6D 2.111 against 2.58 (issue 17's
# accelerometer model, gyro_rate_noise and the IMU's delays, the gyro scale calibration;
# guarded by the per-trial bounds above too; issue 13's 6D goal is 2.2).
@pytest.mark.parametrize('mode', ['9D', '6D'])
def test_broad_mean_below_vqf(broad_results, mode):
    trials = sorted(broad_results)
    assert set(trials) <= set(VQF_DEG), "a trial without VQF's result"
    mean = sum(broad_results[t][mode][0] for t in trials) / len(trials)
    vqf = sum(VQF_DEG[t][mode] for t in trials) / len(trials)
    assert mean < vqf, f'{mode} mean {mean:.3f} deg is not below VQF ({vqf:.3f} deg)'


# Issue 13's second goal: no trial worse than VQF's by more than 25 % (closest: 9D 30, 2.48
# against 2.57; 6D 32, 2.04 against 2.09).
@pytest.mark.parametrize('mode', ['9D', '6D'])
def test_broad_no_trial_worse_than_vqf_by_more_than_25_percent(broad_results, mode):
    worse = {t: round(broad_results[t][mode][0], 3) for t in broad_results
             if broad_results[t][mode][0] > 1.25 * VQF_DEG[t][mode]}
    assert not worse, f'worse than 1.25 x VQF in {mode}: {worse}'


# BROAD's inclination (heading part removed, movement intervals only) of VQF 2.1.2 with its
# defaults (issue 17), deg; ours with config/broad.yaml (9D): mean 0.533 against 0.775.
VQF_INCLINATION_DEG = {
    '02_undisturbed_slow_rotation_B': 0.43,
    '04_undisturbed_slow_rotation_with_breaks_A': 0.79,
    '07_undisturbed_fast_rotation_B': 1.02,
    '08_undisturbed_fast_rotation_with_breaks_A': 1.76,
    '10_undisturbed_slow_translation_A': 0.30,
    '15_undisturbed_fast_translation_A': 0.47,
    '24_disturbed_tapping_A': 0.61,
    '26_disturbed_phone_vibration_A': 0.56,
    '30_disturbed_stationary_magnet_C': 1.25,
    '32_disturbed_attached_magnet_1cm': 0.56,
}


def _inclination(broad_results, trial):
    """Return BROAD's inclination RMSE (deg) of the 9D replay of ``trial``."""
    return broad_results[trial]['9D'][6][1]['inclination_rmse_deg']


# Issue 17's goals for the tilt: the mean below VQF's, and no trial worse than VQF's by more
# than 10 % (closest: 32, 0.558 against 0.56; the others 5-52 % better than VQF).
def test_broad_inclination_mean_below_vqf(broad_results):
    trials = sorted(broad_results)
    mean = sum(_inclination(broad_results, t) for t in trials) / len(trials)
    vqf = sum(VQF_INCLINATION_DEG[t] for t in trials) / len(trials)
    # Issue 17's goal: 0.65 deg (0.533 measured).
    assert mean <= 0.6, f'inclination mean {mean:.3f} deg, VQF {vqf:.3f} deg'
    assert mean < vqf


def test_broad_no_inclination_worse_than_vqf_by_more_than_10_percent(broad_results):
    worse = {t: round(_inclination(broad_results, t), 3) for t in broad_results
             if _inclination(broad_results, t) > 1.1 * VQF_INCLINATION_DEG[t]}
    assert not worse, f'inclination worse than 1.1 x VQF: {worse}'
