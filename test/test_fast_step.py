"""AttitudeEKF's fast step equals the straightforward numpy step to 1e-12.

The reference is ``ReferenceEKF`` of ``benchmarks/bench_filter.py`` (dense F, Q and H,
``np.linalg.inv``, Joseph's form with ``np.eye(9)``), for the default settings in each world
frame. With the robustness features on, ``DenseEKF`` keeps every feature branch of AttitudeEKF
but replaces its fast transition matrix and its expanded Joseph update by the dense ones.
"""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIG_DIR
from estimator import quaternion as quat
from estimator.ekf import AttitudeEKF, UpdateResult
from estimator.params import load_settings
from estimator.settings import FilterSettings

BENCH = Path(__file__).resolve().parents[1] / 'benchmarks' / 'bench_filter.py'
FRAMES = ('enu', 'ned', 'nwu')
UP = {'enu': np.array([0.0, 0.0, 1.0]), 'ned': np.array([0.0, 0.0, -1.0]),
      'nwu': np.array([0.0, 0.0, 1.0])}
NORTH = {'enu': np.array([0.0, 1.0, 0.0]), 'ned': np.array([1.0, 0.0, 0.0]),
         'nwu': np.array([1.0, 0.0, 0.0])}
FEATURES = dict(rest_detection=True, rest_min_duration=0.3, accel_lowpass_time_constant=0.05,
                adaptive_external_accel=True, accel_nis_gate=16.3, mag_norm_tolerance=0.1,
                mag_dip_tolerance=0.1, mag_reference_time_constant=5.0,
                mag_disturbance_timeout=1.0)


def _bench():
    spec = importlib.util.spec_from_file_location('bench_filter', BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _bench()


def steps(seed, frame, n=3000):
    """Return dt, gyro, accel, mag (n) of random motion with rest, shocks and a magnet.

    Rates up to about 6 rad/s (both branches of the closed-form F), random dt (Q rebuilt
    every step), a rest phase, external acceleration and a magnetic disturbance.
    """
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.002, 0.03, n)
    rate = np.cumsum(rng.normal(0.0, 0.3, (n, 3)), axis=0)
    rate = 3.0 * np.tanh(rate / 3.0)
    rest = slice(n // 5, n // 5 + 400)
    rate[rest] = 0.0
    q = quat.from_euler(0.4, -0.3, 2.0)
    g = 9.80665 * UP[frame]
    m = 5e-5 * (math.cos(1.0) * NORTH[frame] - math.sin(1.0) * UP[frame])
    accel, mag = np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        q = quat.normalize(quat.multiply(q, quat.exp_increment(rate[k], dt[k])))
        accel[k] = quat.rotate_to_body(q, g)
        mag[k] = quat.rotate_to_body(q, m)
    accel[n // 2:n // 2 + 60] += rng.normal(0.0, 4.0, 3)  # a shock
    mag[2 * n // 3:2 * n // 3 + 80] *= 1.6  # a magnet nearby
    gyro = rate + np.array([0.01, -0.02, 0.005]) + rng.normal(0.0, 2e-3, (n, 3))
    gyro[rest] = np.array([0.01, -0.02, 0.005]) + rng.normal(0.0, 2e-3, (400, 3))
    accel += rng.normal(0.0, 0.05, (n, 3))
    mag += rng.normal(0.0, 5e-7, (n, 3))
    return dt, gyro, accel, mag


class DenseEKF(AttitudeEKF):
    """AttitudeEKF with the transition matrix and the updates written the dense, plain way."""

    def _transition_top(self, w0, w1, w2, dt):
        f = bench.transition(np.array([w0, w1, w2]), dt, self._skew_block)
        assert np.array_equal(f[3:9], np.eye(9)[3:9])
        return tuple(f[0:3, 0:6].ravel().tolist())

    def _dense_update(self, z, h, r, vertical=None, gate=0.0):
        z = np.array(z)
        p = self._P
        s = h @ p @ h.T + r
        s = 0.5 * (s + s.T)
        s_inv = np.linalg.inv(s)
        nis = float(z @ s_inv @ z)
        if gate > 0.0 and nis > gate:
            return UpdateResult(z, s, nis, False, 'nis_gate')
        k = p @ h.T @ s_inv
        if vertical is not None:
            k[0:3] = np.outer(vertical, vertical) @ k[0:3]
            k[3:9] = 0.0
        self._P = bench.joseph(p, k, h, r)
        self._apply_error((k @ z).tolist())
        return UpdateResult(z, s, nis, True, 'ok')

    def _correct(self, z, h, r, gate=0.0):
        return self._dense_update(z, h, r, gate=gate)

    def _correct_heading(self, z, c, r, u):
        h = np.zeros((3, 9))
        h[:, 0:3] = 2.0 * bench.skew(np.array(c))
        return self._dense_update(z, h, r, vertical=np.array(u))


def _relative(x, y):
    return float(np.abs(x - y).max() / np.abs(y).max())


def _run_pair(a, b, dt, gyro, accel, mag, cov=False):
    """Step both filters; return the largest differences of q, P and the biases.

    The updates' results must agree too: the same reason, and innovation, S and NIS to a
    relative 1e-9 when accepted (S is ill-conditioned after start-up).
    """
    a.initialize(accel[0], mag[0])
    b.initialize(accel[0], mag[0])
    ra = np.diag([0.003, 0.002, 0.004]) if cov else None
    rm = np.diag([3e-13, 2e-13, 4e-13]) if cov else None
    worst = np.zeros(3)
    for k in range(1, len(dt)):
        results = []
        for f in (a, b):
            f.predict(gyro[k], dt[k])
            res = [f.update_accel(accel[k], ra)]
            if k % 3 == 0:
                res.append(f.update_mag(mag[k], rm))
            results.append(res)
        for res_a, res_b in zip(*results):
            assert res_a.reason == res_b.reason, (k, res_a, res_b)
            if res_a.reason == 'ok':
                assert _relative(res_a.innovation, res_b.innovation) < 1e-9, (k, res_a, res_b)
                assert _relative(res_a.S, res_b.S) < 1e-9, (k, res_a, res_b)
                assert abs(res_a.nis - res_b.nis) < 1e-9 * max(1.0, res_b.nis), (k, res_a, res_b)
        worst = np.maximum(worst, [np.abs(a.q - b.q).max(), np.abs(a.P - b.P).max(),
                                   np.abs(np.r_[a.gyro_bias - b.gyro_bias,
                                                a.accel_bias - b.accel_bias]).max()])
    return worst


class _RefAdapter:
    """Drive ReferenceEKF through the AttitudeEKF calls used by ``_run_pair``."""

    def __init__(self, settings, dt):
        self.settings = settings
        self.ref = None

    def initialize(self, accel, mag):
        f = AttitudeEKF(self.settings)
        f.initialize(accel, mag)
        self.ref = bench.ReferenceEKF(f)

    def predict(self, gyro, dt):
        self.ref.predict(gyro, dt)

    def update_accel(self, accel, cov=None):
        return UpdateResult(*self.ref.update_accel(accel), True, 'ok')

    def update_mag(self, mag, cov=None):
        return UpdateResult(*self.ref.update_mag(mag), True, 'ok')

    q = property(lambda self: self.ref.q)
    P = property(lambda self: self.ref.P)
    gyro_bias = property(lambda self: self.ref.bg)
    accel_bias = property(lambda self: self.ref.ba)


@pytest.mark.parametrize('frame', FRAMES)
@pytest.mark.parametrize('variant', [{}, {'gyro_step_rate': 'latest'},
                                     {'a_matrix_block': 'zero', 'magnetic_declination': 0.2}])
def test_fast_step_equals_reference(frame, variant):
    # The benchmark's reference filter has no NIS gate: compared without the default one.
    settings = FilterSettings(world_frame=frame, accel_nis_gate=0.0, **variant)
    dt, gyro, accel, mag = steps(1, frame, n=1500)
    worst = _run_pair(AttitudeEKF(settings), _RefAdapter(settings, dt), dt, gyro, accel, mag)
    assert worst.max() < 1e-12, worst


@pytest.mark.parametrize('frame', FRAMES)
def test_fast_math_equals_dense_math_with_features(frame):
    settings = FilterSettings(world_frame=frame, **FEATURES)
    dt, gyro, accel, mag = steps(2, frame, n=2500)
    fast, dense = AttitudeEKF(settings), DenseEKF(settings)
    worst = _run_pair(fast, dense, dt, gyro, accel, mag)
    assert worst.max() < 1e-12, worst
    # Every feature branch ran (in both, with the same decisions).
    assert fast.zero_rate_updates > 0 and fast.external_accel_updates > 0
    assert fast.skipped_updates['mag_disturbed'] > 0
    assert fast.skipped_updates == dense.skipped_updates
    assert fast.zero_rate_updates == dense.zero_rate_updates


def test_fast_math_equals_dense_math_broad_settings():
    # config/broad.yaml: rest detection and zero-rate updates, the world-frame accelerometer
    # low-pass, the learned and gated magnetic reference, the frozen accelerometer bias.
    settings, _ = load_settings([CONFIG_DIR / 'broad.yaml'])
    dt, gyro, accel, mag = steps(4, 'enu', n=2500)
    fast, dense = AttitudeEKF(settings), DenseEKF(settings)
    worst = _run_pair(fast, dense, dt, gyro, accel, mag)
    assert worst.max() < 1e-12, worst
    assert fast.zero_rate_updates > 0 and fast.zero_rate_updates == dense.zero_rate_updates
    assert fast.skipped_updates['mag_disturbed'] > 0
    assert fast.skipped_updates == dense.skipped_updates
    np.testing.assert_allclose(fast.magnetic_reference, dense.magnetic_reference, rtol=1e-12)


@pytest.mark.parametrize('variant', [
    dict(integrator='suh3', process_noise='per_step', sign_flip=True,
         learn_magnetic_reference=False, magnetic_field_strength=5e-5, magnetic_dip=1.0),
    dict(use_mag=False, initial_heading_sigma=0.05),
    dict(accel_nis_gate=16.3)])
def test_fast_math_equals_dense_math_other_settings(variant):
    settings = FilterSettings(world_frame='nwu', **variant)
    dt, gyro, accel, mag = steps(3, 'nwu', n=1500)
    worst = _run_pair(AttitudeEKF(settings), DenseEKF(settings), dt, gyro, accel, mag,
                      cov=True)
    assert worst.max() < 1e-12, worst
