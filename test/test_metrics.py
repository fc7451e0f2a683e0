"""Tests of estimator.metrics: angle errors and their split, the note's metric, BROAD's rule."""

import json
import math

import numpy as np
import pytest

from estimator import metrics
from estimator import quaternion as qm


def _random_q(n, seed):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _world_rot(axis, angle, q):
    """Return ``R(axis, angle)`` applied on the world side of ``q`` (q_est = dq (x) q)."""
    dq = qm.from_axis_angle(np.broadcast_to(axis, (len(q), 3)), angle)
    return qm.multiply(dq, q)


def test_sign_invariance():
    q_true = _random_q(200, 1)
    q_est = _world_rot([1.0, 2.0, 3.0], 0.1, q_true)
    base = metrics.angle_errors(q_est, q_true)
    for a, b in ((-q_est, q_true), (q_est, -q_true), (-q_est, -q_true)):
        e = metrics.angle_errors(a, b)
        np.testing.assert_allclose(e.total, base.total, atol=1e-12)
        np.testing.assert_allclose(e.heading, base.heading, atol=1e-12)
        np.testing.assert_allclose(e.inclination, base.inclination, atol=1e-12)
    np.testing.assert_allclose(base.total, 0.1, atol=1e-12)


@pytest.mark.parametrize('angle', [1e-7, 1e-3, 0.5, 3.0])
def test_known_angles(angle):
    q_true = _random_q(50, 2)
    # A rotation on the body side has the same angle too.
    q_body = qm.multiply(q_true, qm.from_axis_angle(np.array([[0.3, -1.0, 0.2]] * 50), angle))
    np.testing.assert_allclose(metrics.angle_errors(q_body, q_true).total, angle,
                               rtol=1e-9, atol=1e-14)


def test_pure_yaw_error_is_heading_only():
    q_true = _random_q(100, 3)
    q_est = _world_rot([0.0, 0.0, 1.0], 0.2, q_true)
    e = metrics.angle_errors(q_est, q_true)
    np.testing.assert_allclose(e.heading, 0.2, atol=1e-12)
    np.testing.assert_allclose(e.inclination, 0.0, atol=1e-7)
    np.testing.assert_allclose(e.total, 0.2, atol=1e-12)
    e = metrics.angle_errors(_world_rot([0.0, 0.0, 1.0], -0.3, q_true), q_true)
    np.testing.assert_allclose(e.heading, -0.3, atol=1e-12)


def test_pure_tilt_error_is_inclination_only():
    q_true = _random_q(100, 4)
    # Horizontal axes in the world: tilt errors.
    for axis in ([1.0, 0.0, 0.0], [1.0, -2.0, 0.0]):
        e = metrics.angle_errors(_world_rot(axis, 0.05, q_true), q_true)
        np.testing.assert_allclose(e.heading, 0.0, atol=1e-12)
        np.testing.assert_allclose(e.inclination, 0.05, atol=1e-12)


def test_combined_error_split():
    q_true = _random_q(10, 5)
    # q_err = tilt (x) yaw: both parts recovered exactly.
    tilt = qm.from_axis_angle([0.0, 1.0, 0.0], 0.04)
    yaw = qm.from_axis_angle([0.0, 0.0, 1.0], 0.07)
    q_est = qm.multiply(qm.multiply(tilt, yaw), q_true)
    e = metrics.angle_errors(q_est, q_true)
    np.testing.assert_allclose(e.heading, 0.07, atol=1e-12)
    np.testing.assert_allclose(e.inclination, 0.04, atol=1e-12)
    assert np.all(e.total < 0.04 + 0.07) and np.all(e.total > 0.07)


def test_raw_metric_and_flipped_estimate():
    q_true = _random_q(101, 6)
    mse, rmse = metrics.raw_component_mse(q_true, q_true)
    assert rmse == 0.0 and mse.shape == (4,)
    q_est = q_true.copy()
    q_est[1::2] *= -1.0
    mse, rmse = metrics.raw_component_mse(q_est, q_true)
    # Flipped samples contribute (2 q)^2; the angle metric sees no error at all.
    expected = np.mean((2.0 * q_true[1::2]) ** 2, axis=0) * 50 / 100
    np.testing.assert_allclose(mse, expected, rtol=1e-12)
    assert rmse == pytest.approx(math.sqrt(np.mean(expected)))
    assert rmse > 0.5
    np.testing.assert_allclose(metrics.angle_errors(q_est, q_true).total, 0.0, atol=1e-7)
    # Sample 0 is skipped by default.
    q_est2 = q_true.copy()
    q_est2[0] = -q_est2[0]
    assert metrics.raw_component_mse(q_est2, q_true)[1] == 0.0
    assert metrics.raw_component_mse(q_est2, q_true, start=0)[1] > 0.0


def test_raw_metric_with_positive_truth():
    # A continuous truth through eta < 0 against an estimate flipped to eta >= 0.
    q_true = qm.from_axis_angle([[1.0, 0.0, 0.0]] * 100, np.linspace(0.0, 4.0 * math.pi, 100))
    q_flip = metrics.positive_scalar(q_true)
    assert np.all(q_flip[:, 3] >= 0.0) and np.sum(q_true[:, 3] < 0.0) > 30
    assert metrics.raw_component_mse(q_flip, q_true)[1] > 0.3
    assert metrics.raw_component_mse(q_flip, q_true, truth_sign='positive')[1] == 0.0
    with pytest.raises(ValueError, match='truth_sign'):
        metrics.raw_component_mse(q_flip, q_true, truth_sign='flip')


def test_format_note_line():
    line = metrics.format_note_line('EKFForQuat', [8.5e-6, 1.41e-5, 1.69e-5, 3.5e-5], 0.0043171)
    assert line == ('state MSE of EKFForQuat: [8.50e-06 1.41e-05 1.69e-05 3.50e-05], '
                    'RMSE: 0.004317')


T0 = 1_622_505_600_000_000_000
DT = 3_500_000


def _trial(n=1000, seed=7):
    stamps = T0 + np.arange(n, dtype=np.int64) * DT
    return stamps, _random_q(n, seed)


def test_broad_9d_matches_rule_and_counts_missing():
    stamps, q_ref = _trial()
    rng = np.random.default_rng(8)
    angles = rng.uniform(0.0, 0.1, size=len(stamps))
    axes = rng.normal(size=(len(stamps), 3))
    q_est = qm.multiply(qm.from_axis_angle(axes, angles), q_ref)
    intervals = [(stamps[100], stamps[400]), (stamps[600], stamps[900] + 1)]
    keep = np.ones(len(stamps), dtype=bool)
    keep[[150, 151, 700]] = False  # three estimates missing inside, one outside
    keep[50] = False
    score = metrics.broad_rmse(stamps[keep], -q_est[keep], stamps, q_ref, intervals)
    inside = np.zeros(len(stamps), dtype=bool)
    inside[100:400] = True
    inside[600:901] = True
    scored = inside & keep
    assert score.n_missing == 3
    assert score.n_scored == int(scored.sum()) == 300 + 301 - 3
    expected = math.degrees(math.sqrt(np.mean(angles[scored] ** 2)))
    assert score.rmse_deg == pytest.approx(expected, rel=1e-9)


def test_broad_reference_gaps_are_not_missing():
    stamps, q_ref = _trial()
    ref_keep = np.arange(len(stamps)) % 10 != 0  # NaN ground truth dropped
    score = metrics.broad_rmse(stamps, q_ref, stamps[ref_keep], q_ref[ref_keep],
                               [(stamps[0], stamps[-1] + 1)])
    assert score.n_missing == 0 and score.n_scored == int(ref_keep.sum())
    assert score.rmse_deg == pytest.approx(0.0, abs=1e-5)


def test_broad_no_estimates():
    stamps, q_ref = _trial(n=20)
    score = metrics.broad_rmse([], np.zeros((0, 4)), stamps, q_ref, [(stamps[0], stamps[10])])
    assert score.n_missing == 10 and score.n_scored == 0 and math.isnan(score.rmse_deg)


def test_broad_6d_removes_constant_heading_offset_exactly():
    stamps, q_ref = _trial()
    q_est = _world_rot([0.0, 0.0, 1.0], 2.5, q_ref)  # far beyond small angles
    iv = [(stamps[0], stamps[-1] + 1)]
    assert metrics.broad_rmse(stamps, q_est, stamps, q_ref, iv).rmse_deg \
        == pytest.approx(math.degrees(2.5))
    s6 = metrics.broad_rmse(stamps, q_est, stamps, q_ref, iv, mode='6d')
    assert s6.rmse_deg == pytest.approx(0.0, abs=1e-5)
    assert s6.heading_offset_deg == pytest.approx(math.degrees(2.5))
    # A tilt error plus the offset: 6D leaves the tilt, inclination sees only the tilt.
    q_est2 = _world_rot([1.0, 0.0, 0.0], 0.02, q_est)
    assert metrics.broad_rmse(stamps, q_est2, stamps, q_ref, iv, mode='6d').rmse_deg \
        == pytest.approx(math.degrees(0.02), rel=1e-6)
    assert metrics.broad_rmse(stamps, q_est2, stamps, q_ref, iv, mode='inclination').rmse_deg \
        == pytest.approx(math.degrees(0.02), rel=1e-9)


def test_broad_6d_keeps_heading_drift():
    stamps, q_ref = _trial()
    drift = np.linspace(-0.1, 0.1, len(stamps)) + 1.0
    q_est = qm.multiply(qm.from_axis_angle(np.array([[0.0, 0.0, 1.0]] * len(stamps)), drift),
                        q_ref)
    s6 = metrics.broad_rmse(stamps, q_est, stamps, q_ref, [(stamps[0], stamps[-1] + 1)], '6d')
    assert s6.heading_offset_deg == pytest.approx(math.degrees(1.0), rel=1e-6)
    assert s6.rmse_deg == pytest.approx(math.degrees(np.sqrt(np.mean((drift - 1.0) ** 2))),
                                        rel=1e-4)


@pytest.mark.parametrize('mode', metrics.MODES)
def test_broad_batches_equal_broad_rmse_on_the_same_samples(mode):
    """Batch sums (two passes for 6D) give broad_rmse's scores, however the batches are cut."""
    stamps, q_ref = _trial(n=3000, seed=11)
    rng = np.random.default_rng(12)
    yaw = 0.7 + np.cumsum(rng.normal(0.0, 0.01, size=len(stamps)))  # offset and drift
    q_est = _world_rot([0.0, 0.0, 1.0], yaw, q_ref)
    q_est = qm.multiply(qm.from_axis_angle(rng.normal(size=(len(stamps), 3)),
                                           rng.uniform(0.0, 0.05, len(stamps))), q_est)
    q_est[::2] *= -1.0  # sign flips change nothing
    intervals = [(stamps[10], stamps[1200]), (stamps[1500], stamps[2990])]
    keep = np.ones(len(stamps), dtype=bool)
    keep[[20, 21, 1600]] = False
    want = metrics.broad_rmse(stamps[keep], q_est[keep], stamps, q_ref, intervals, mode)
    inside = metrics.in_intervals(stamps, intervals)
    sel = inside & keep
    assert want.n_missing == int(np.count_nonzero(inside & ~keep)) == 3
    for size in (len(stamps), 1, 97, 1000):
        edges = list(range(0, len(stamps), size)) + [len(stamps)]

        def batches():
            return ((q_est[a:b][sel[a:b]], q_ref[a:b][sel[a:b]])
                    for a, b in zip(edges[:-1], edges[1:]))
        got, incl = metrics.broad_rmse_batches(batches, (mode, 'inclination'), n_missing=3)
        assert got.n_scored == want.n_scored and got.n_missing == 3
        assert got.rmse_deg == pytest.approx(want.rmse_deg, rel=1e-9)
        assert got.heading_offset_deg == pytest.approx(want.heading_offset_deg, rel=1e-9,
                                                       abs=1e-12)
        incl_want = metrics.broad_rmse(stamps[keep], q_est[keep], stamps, q_ref, intervals,
                                       'inclination')
        assert incl.rmse_deg == pytest.approx(incl_want.rmse_deg, rel=1e-9)
    if mode == '6d':  # an offset far from small angles was removed
        assert abs(want.heading_offset_deg) > 20.0


def test_broad_batches_without_samples_and_bad_modes():
    (score,) = metrics.broad_rmse_batches(lambda: iter([(np.zeros((0, 4)), np.zeros((0, 4)))]),
                                          ('6d',), n_missing=4)
    assert math.isnan(score.rmse_deg) and score.n_scored == 0 and score.n_missing == 4
    with pytest.raises(ValueError, match='modes'):
        metrics.broad_rmse_batches(lambda: iter([]), ('7d',))
    stamps = np.array([5, 10, 15, 20, 25])
    np.testing.assert_array_equal(metrics.in_intervals(stamps, [(10, 15), (20, 26)]),
                                  [False, True, False, True, True])


def test_load_broad_intervals(tmp_path):
    side = tmp_path / 'trial.broad.json'
    side.write_text(json.dumps({'movement_intervals': [
        {'start_stamp_ns': 10, 'last_stamp_ns': 19, 'end_stamp_ns': 20},
        {'start_stamp_ns': 30, 'last_stamp_ns': 39, 'end_stamp_ns': 40}]}))
    assert metrics.load_broad_intervals(side) == [(10, 20), (30, 40)]
    (tmp_path / 'trial').mkdir()
    assert metrics.load_broad_intervals(tmp_path / 'trial') == [(10, 20), (30, 40)]
    with pytest.raises(ValueError, match='sidecar'):
        metrics.load_broad_intervals(tmp_path / 'none.json')


def test_load_real_broad_intervals():
    from conftest import BROAD_DIR
    side = BROAD_DIR / '30_disturbed_stationary_magnet_C.broad.json'
    if not side.exists():
        pytest.skip(f'BROAD data not found at {BROAD_DIR}')
    ivs = metrics.load_broad_intervals(side)
    assert len(ivs) == 3
    assert ivs[0] == (1622505630296000000, 1622505663714000000)


def test_convergence_time():
    t = np.arange(10) * 0.5
    err = np.array([5, 4, 0.5, 2, 0.9, 0.5, 0.1, 0.2, 0.1, 0.0])
    assert metrics.convergence_time(t, err, 1.0) == pytest.approx(2.0)
    assert metrics.convergence_time(t, err, 10.0) == 0.0
    assert math.isnan(metrics.convergence_time(t, np.r_[err[:-1], 3.0], 1.0))
    with pytest.raises(ValueError):
        metrics.convergence_time(t, err[:-1], 1.0)
