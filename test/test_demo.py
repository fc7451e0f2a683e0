"""The ``make run`` path end to end: ``estimator.demo`` with ``estimator.player``.

``make run SPEED=0`` runs ``python -m estimator.demo --bag bags/auv_waves --params-file
config/auv_waves.yaml --speed 0``: the real node as a subprocess (its default
``qos_reliability: best_effort`` subscriptions), ``BagPlayer`` in lock step, the estimates
matched with the bag's ground truth by stamp and the RMSE report. The test runs that command
on the first ``DURATION_S`` s of the bundled bag and checks every number the report prints
against the same messages run offline and scored here by hand. ``BagPlayer``'s pacing at a
speed factor and ``rmse_report``'s pairing by stamp are checked on their own.

The demo's topics are not namespaced, so it runs in the domain of the environment
(``ROS_DOMAIN_ID``: ``make`` picks one per run; ``test/conftest.py`` sets a default).
"""

import math
import os
from pathlib import Path
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from estimator import bag as bagio
from estimator import metrics
from estimator.core import EstimatorCore
from estimator.params import load_settings

pytestmark = pytest.mark.ros

REPO_ROOT = Path(__file__).resolve().parents[1]
BAG = REPO_ROOT / 'bags' / 'auv_waves'
PARAMS = REPO_ROOT / 'config' / 'auv_waves.yaml'
DURATION_S = 15.255  # between two samples: no float edge at the end
WARMUP_S = 10.0


def _env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env


def _rms_deg(a):
    return math.degrees(math.sqrt(float(np.mean(np.square(a)))))


@pytest.fixture(scope='module')
def bundled_bag():
    if not (BAG / 'metadata.yaml').exists():
        pytest.skip(f'the bundled bag {BAG.name} is not in bags/')
    return BAG


def test_make_run_at_speed_zero_reports_the_offline_rmse(bundled_bag):
    cmd = [sys.executable, '-m', 'estimator.demo', '--bag', str(bundled_bag),
           '--params-file', str(PARAMS), '--speed', '0', '--duration', str(DURATION_S)]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=_env(), capture_output=True, text=True,
                          timeout=180)
    out = proc.stdout
    assert proc.returncode == 0, out + proc.stderr
    assert 'node stopped with SIGINT: exit code 0' in out, out

    # What the played part holds: the IMU messages of the first DURATION_S s (log time).
    imu = bagio.read_topic_arrays(bundled_bag, ['/imu/data_raw'])['/imu/data_raw']
    t0 = int(bagio.bag_info(bundled_bag)['start_ns'])
    n_played = int(np.sum(np.asarray(imu['stamps_ns']) - t0 <= DURATION_S * 1e9))
    assert n_played > 100 * (DURATION_S - 1)
    # Lock step: every IMU message sent got its estimate, none was dropped.
    m = re.search(r'demo: (\d+) estimates for (\d+) IMU messages sent \((\d+) in the played',
                  out)
    assert m, out
    assert [int(g) for g in m.groups()] == [n_played] * 3, out

    # The same messages offline, through the core the node and the replay share (in the
    # replay's order), matched with the truth by stamp and scored by hand.
    fs, ns = load_settings([PARAMS])
    core = EstimatorCore(fs, ns)
    stamps, q = [], []
    for topic, _, msg in bagio.iter_messages(bundled_bag, ['/imu/data_raw', '/imu/mag']):
        if topic == '/imu/mag':
            core.on_mag(msg)
            continue
        if len(stamps) == n_played:
            break
        est = core.on_imu(msg)
        stamps.append(est.stamp_ns)
        q.append(est.orientation)
    stamps, q = np.array(stamps), np.array(q)
    gt = bagio.read_topic_arrays(bundled_bag, ['/ground_truth/pose'])['/ground_truth/pose']
    truth = {int(t): gq for t, gq in zip(gt['stamps_ns'], gt['q'])}
    assert all(int(t) in truth for t in stamps)
    q_true = np.array([truth[int(t)] for t in stamps])
    dots = np.abs(np.sum(q * q_true, axis=1)) / (np.linalg.norm(q, axis=1)
                                                 * np.linalg.norm(q_true, axis=1))
    total = 2.0 * np.arccos(np.clip(dots, 0.0, 1.0))
    err = metrics.angle_errors(q, q_true)
    assert np.allclose(err.total, total, atol=1e-9)

    m = re.search(r'RMSE against /ground_truth/pose \((\d+) stamps matched', out)
    assert m and int(m.group(1)) == n_played, out
    rows = {}
    for line in out.splitlines():
        parts = line.split()
        if parts[:1] == ['all'] or parts[:2] == ['after', f'{WARMUP_S:g}']:
            rows[parts[0]] = [float(v) for v in parts[-5:]]
    assert set(rows) == {'all', 'after'}, out
    late = stamps >= stamps[0] + int(WARMUP_S * 1e9)
    for name, sel in (('all', np.ones(len(stamps), dtype=bool)), ('after', late)):
        n, tot, inc, hdg, worst = rows[name]
        assert n == int(sel.sum())
        expected = (_rms_deg(total[sel]), _rms_deg(err.inclination[sel]),
                    _rms_deg(err.heading[sel]), math.degrees(total[sel].max()))
        # The report prints 3 decimals; in lock step the node's estimates are the replay's
        # (a magnetometer message sent while an IMU message was still in flight was taken
        # before it: 0.005 deg apart here).
        assert np.allclose((tot, inc, hdg, worst), expected, atol=1.5e-3), (name, rows[name],
                                                                            expected)
    # The filter converged on this bag: the report is not all noise.
    assert rows['after'][1] < 2.0


def test_bag_player_paces_at_the_speed_factor(bundled_bag):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Imu, MagneticField

    from estimator.player import BagPlayer, load_messages

    seconds, speed = 4.0, 8.0
    ns = f'/player_test_{os.getpid()}'
    messages = [(ns + topic, t, msg) for topic, t, msg in
                load_messages(bundled_bag, duration_s=seconds)]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('player_test', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        got = []
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, cls in ((f'{ns}/imu/data_raw', Imu), (f'{ns}/imu/mag', MagneticField)):
            node.create_subscription(
                cls, topic, lambda msg, topic=topic: got.append(
                    (topic, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)),
                qos)
        player = BagPlayer(node, messages, qos=qos)
        assert player.wait_for_subscribers(executor, topics=list(player.publishers))
        start = time.monotonic()
        n = player.play(executor, speed=speed)
        elapsed = time.monotonic() - start
        assert n == len(messages)
        span_s = (messages[-1][1] - messages[0][1]) * 1e-9
        # Paced: never faster than the recorded rate times speed; generous ceiling for load.
        assert span_s / speed * 0.98 <= elapsed < span_s / speed + 2.0, (elapsed, span_s)
        deadline = time.monotonic() + 10.0
        while len(got) < n and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        # Every message arrived with its header stamp unchanged, each topic in order.
        sent = [(topic, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                for topic, _, msg in messages]
        for topic in player.publishers:
            assert [g for g in got if g[0] == topic] == [s for s in sent if s[0] == topic]
        assert player.sent == {t: sum(1 for s in sent if s[0] == t) for t in player.publishers}
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_rmse_report_pairs_estimates_with_the_truth_of_their_stamp():
    from estimator.demo import rmse_report

    rng = np.random.default_rng(3)
    n = 400
    ref_stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    ref_q = rng.normal(size=(n, 4))
    ref_q /= np.linalg.norm(ref_q, axis=1)[:, None]
    # Estimates: the truth turned 2 deg about the world's vertical (a heading error), for
    # every second stamp, in shuffled order, plus stamps the truth does not have.
    half = math.radians(1.0)
    turn = np.array([0.0, 0.0, math.sin(half), math.cos(half)])  # x, y, z, w

    def world_turn(q):  # turn (x) q, written out: Hamilton's product, scalar last
        a, b = turn, q
        return np.concatenate([a[3] * b[:3] + b[3] * a[:3] + np.cross(a[:3], b[:3]),
                               [a[3] * b[3] - a[:3] @ b[:3]]])

    idx = rng.permutation(np.arange(0, n, 2))
    est_stamps = np.concatenate([ref_stamps[idx], ref_stamps[-1] + np.arange(1, 6)])
    est_q = np.concatenate([np.array([world_turn(q) for q in ref_q[idx]]),
                            rng.normal(size=(5, 4))])
    lines = rmse_report(est_stamps, est_q, ref_stamps, ref_q, warmup_s=2.0)
    assert f'({n // 2} stamps matched' in lines[0]
    rows = {line.split()[0]: [float(v) for v in line.split()[-5:]] for line in lines[2:]}
    late = int(np.sum(ref_stamps[::2] >= ref_stamps[0] + 2_000_000_000))
    assert rows['all'] == [n // 2, 2.0, 0.0, 2.0, 2.0]
    assert rows['after'] == [late, 2.0, 0.0, 2.0, 2.0]
