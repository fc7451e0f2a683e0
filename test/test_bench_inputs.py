"""The live benchmarks' synthetic input is a physically consistent motion.

``benchmarks/bench_node.py`` (and the soak, which uses its publisher) sends a swing about a
fixed axis: the gyro's rate, the accelerometer's gravity and the magnetometer's field must
describe the same rotation, or the node's default gates reject updates and the CPU figures
are those of a node skipping work.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from estimator import quaternion as qm

BENCH = Path(__file__).resolve().parents[1] / 'benchmarks' / 'bench_node.py'


@pytest.fixture(scope='module')
def bench():
    spec = importlib.util.spec_from_file_location('bench_node_under_test', BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize('angle', [-0.5, -0.1, 0.0, 0.3, 0.5])
@pytest.mark.parametrize('vector', [(0.0, 0.0, 9.80665), (0.0, 2.7e-5, -4.2e-5),
                                    (1.0, 2.0, 3.0)])
def test_to_body_is_the_seed_rotation_matrix(bench, angle, vector):
    q = qm.from_axis_angle(np.array(bench.SWING_AXIS), angle)
    want = qm.rotate_to_body(q, np.array(vector))
    got = bench._to_body(angle, vector)
    assert np.allclose(got, want, rtol=0, atol=1e-12 * np.linalg.norm(vector))


def test_integrated_rate_gives_the_attitude_the_vectors_describe(bench):
    # q_{k+1} = q_k (x) exp(w dt): integrating the published rate over 5 s at 1 kHz (the
    # midpoint rate of each step) must land on the swing's angle, whose C(q) the
    # accelerometer and the magnetometer samples are rotated by.
    dt = 1e-3
    q = qm.from_axis_angle(np.array(bench.SWING_AXIS), bench._swing(0.0)[1])
    worst = 0.0
    for k in range(5000):
        w, _ = bench._swing((k + 0.5) * dt)
        q = qm.normalize(qm.multiply(q, qm.exp_increment(np.array(w), dt)))
        _, angle = bench._swing((k + 1) * dt)
        want = qm.from_axis_angle(np.array(bench.SWING_AXIS), angle)
        worst = max(worst, qm.angle_between(q, want))
    assert worst < 1e-6
    # The swing is a real motion: the rate reaches 0.5 rad * 2 pi 0.2 Hz.
    rates = [np.linalg.norm(bench._swing(t)[0]) for t in np.linspace(0.0, 5.0, 101)]
    assert max(rates) == pytest.approx(bench.SWING_RAD * 2 * np.pi * bench.SWING_HZ, rel=1e-3)
