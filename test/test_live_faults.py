"""Live faults on the real node: a driver that restarts, a looped bag, a quiet magnetometer.

The node (``estimator.node``'s class, real rclpy, loopback DDS) runs in this process on an
executor thread of its own; a test-side node in the main thread publishes into it and reads
its ``attitude/pose`` and ``/diagnostics``. The expected behaviour of each case is the
README's ("Robustness: live faults"). The 1 kHz case has a publisher process and a process
of two parameter clients of its own (``python test/test_live_faults.py --publish NS RATE
SECONDS``, ``--storm NS SECONDS OUT``).

Domain: ``ROS_DOMAIN_ID`` of the environment (``conftest.py`` sets a default), discovery on
localhost, topics in a namespace of this pytest process.
"""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
NS = f'/live_faults_{os.getpid()}'
NODE_FQN = f'{NS}/attitude_estimator'
G = 9.80665
OK, WARN, ERROR = b'\x00', b'\x01', b'\x02'

pytestmark = pytest.mark.ros


def _imu(t_ns, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, G)):
    from sensor_msgs.msg import Imu

    m = Imu()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(t_ns), 1_000_000_000)
    m.header.frame_id = 'imu_link'
    m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = map(float, gyro)
    a = m.linear_acceleration
    a.x, a.y, a.z = map(float, accel)
    m.orientation_covariance[0] = -1.0
    return m


@pytest.fixture(scope='module')
def context():
    """Return an rclpy context of the environment's domain (no signal handlers)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']),
               signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


class Live:
    """The node under test on its own executor thread, and the test side in this thread."""

    def __init__(self, ctx, process=False, **overrides):
        """Start the node with parameter ``overrides``; ``process``: as its own process."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import Imu, MagneticField

        from estimator.node import node_class

        self.ctx = ctx
        self.node = self.proc = None
        if process:  # its own interpreter: no GIL shared with the test side
            args = [f'{k}:={str(v).lower() if isinstance(v, bool) else v}'
                    for k, v in overrides.items()]
            env = dict(os.environ, PYTHONPATH=f'{REPO_ROOT}{os.pathsep}'
                       f'{os.environ.get("PYTHONPATH", "")}')
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'estimator.node', '--ros-args', '-r', f'__ns:={NS}']
                + [a for arg in args for a in ('-p', arg)], env=env)
        else:
            self.node = node_class()(
                context=ctx, namespace=NS,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
            self.node_executor = SingleThreadedExecutor(context=ctx)
            self.node_executor.add_node(self.node)
            self.thread = threading.Thread(target=self.node_executor.spin, daemon=True)
            self.thread.start()

        self.side = rclpy.create_node('live_faults_side', namespace=NS, context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.side)
        self.qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.imu_type, self.mag_type = Imu, MagneticField
        self.imu_pub = self.side.create_publisher(Imu, 'imu/data_raw', self.qos)
        self.mag_pub = self.side.create_publisher(MagneticField, 'imu/mag', self.qos)
        self.poses = []
        self.diags = []
        self.side.create_subscription(PoseStamped, 'attitude/pose', self._on_pose, self.qos)
        self.side.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        subs = ['attitude/pose', '/diagnostics']
        assert self.spin_until(lambda: self.imu_pub.get_subscription_count() > 0 and all(
            self.side.count_publishers(s if s.startswith('/') else f'{NS}/{s}') > 0
            for s in subs) and (self.node is None or self.node._imu_sub.get_publisher_count())
            and all(sub.get_publisher_count() > 0 for sub in self.side.subscriptions),
            20.0), 'the node did not come up'
        self.spin_for(0.3)

    def _on_pose(self, msg):
        st, o = msg.header.stamp, msg.pose.orientation
        self.poses.append((st.sec * 1_000_000_000 + st.nanosec, (o.x, o.y, o.z, o.w),
                           time.monotonic()))

    def _on_diag(self, msg):
        for s in msg.status:
            if s.hardware_id == NODE_FQN:
                self.diags.append((time.monotonic(), s.level, s.message,
                                   {kv.key: kv.value for kv in s.values}))

    def spin_until(self, predicate, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def spin_for(self, seconds):
        self.spin_until(lambda: False, seconds)

    def diags_after(self, t0, level=None):
        return [d for d in self.diags if d[0] > t0 and (level is None or d[1] == level)]

    def stream(self, pub, seconds, rate, make=None, mag=None, mag_every=4):
        """Publish IMU messages at ``rate`` Hz of wall time, stamped now; return the count.

        :param make: ``t_ns -> Imu`` (default: a still, level sensor).
        :param mag: a MagneticField to send every ``mag_every``-th IMU message, or None.
        """
        period = 1.0 / rate
        t_start = time.monotonic()
        n = 0
        while n < round(seconds * rate):
            target = t_start + n * period
            self.spin_until(lambda: time.monotonic() >= target, 1.0)
            t = time.time_ns()
            if mag is not None and n % mag_every == 0:
                mag.header.stamp.sec, mag.header.stamp.nanosec = divmod(t, 1_000_000_000)
                self.mag_pub.publish(mag)
            pub.publish(make(t) if make is not None else _imu(t))
            n += 1
        return n

    def close(self):
        """Stop the node (SIGINT to its process: it must exit with 0) and the test side."""
        if self.proc is not None:
            self.proc.send_signal(signal.SIGINT)
            try:
                rc = self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait()
            assert rc == 0, rc
        else:
            self.node_executor.shutdown()
            self.thread.join(5.0)
            self.node.destroy_node()
        self.executor.shutdown()
        self.side.destroy_node()


@pytest.fixture
def live(context):
    """Return ``start(**overrides) -> Live``; the node is destroyed at the end of the test."""
    started = []

    def start(**overrides):
        lv = Live(context, **overrides)
        started.append(lv)
        return lv

    yield start
    for lv in started:
        lv.close()


# --- the driver restarts: its publisher destroyed and re-created ----------------------------

def test_imu_publisher_recreated_node_resumes(live):
    lv = live(use_mag=False, diagnostics_period=0.1, input_timeout=0.5)
    sent = lv.stream(lv.imu_pub, 1.0, 100.0)
    assert lv.spin_until(lambda: len(lv.poses) >= 0.9 * sent, 5.0), (len(lv.poses), sent)
    assert lv.spin_until(lambda: lv.diags_after(time.monotonic() - 0.5, OK), 5.0), lv.diags[-3:]
    n_before = len(lv.poses)
    lv.side.destroy_publisher(lv.imu_pub)
    t_gone = time.monotonic()
    assert lv.spin_until(lambda: lv.diags_after(t_gone, ERROR), 5.0), lv.diags[-3:]
    err = lv.diags_after(t_gone, ERROR)[0]
    assert 'no IMU message for' in err[2], err
    # The driver comes back: a new publisher, the same node, no restart.
    pub = lv.side.create_publisher(lv.imu_type, 'imu/data_raw', lv.qos)
    assert lv.spin_until(lambda: pub.get_subscription_count() > 0
                         and lv.node._imu_sub.get_publisher_count() > 0, 10.0)
    lv.spin_for(0.2)
    t_back = time.monotonic()
    sent = lv.stream(pub, 1.5, 100.0)
    assert lv.spin_until(lambda: len(lv.poses) >= n_before + 0.9 * sent, 5.0), \
        (len(lv.poses), n_before, sent)
    assert lv.spin_until(lambda: lv.diags_after(t_back + 0.5, OK), 5.0), lv.diags[-3:]
    after = [d for d in lv.diags if d[0] > t_back]
    assert after and after[-1][1] == OK, after[-3:]
    values = lv.diags[-1][3]
    # One core all along (not restarted): its count goes on from the messages before.
    assert int(values['imu_messages']) > n_before + 0.5 * sent, (values, n_before, sent)
    assert values['initialized'] == 'True'
    # The gap (the time ERROR took to show, plus the re-discovery) decides: integrated when
    # shorter than max_dt (1 s); when longer, bridged (up to max_gap, 10 s) or, when the
    # accelerometer disagrees with the prior or it is longer, re-initialised.
    gap_s = (lv.poses[n_before][0] - lv.poses[n_before - 1][0]) * 1e-9
    gaps = int(values['imu_gaps_bridged']) + int(values['imu_gaps_reinitialized'])
    assert gaps == (1 if gap_s > 1.0 else 0), (gap_s, values)


# --- a looped bag with /clock under use_sim_time --------------------------------------------

def _bag_events(seconds):
    from estimator.player import to_rclpy
    from estimator import bag as bagio
    from estimator.replay import load_inputs

    inputs = load_inputs(REPO_ROOT / 'bags' / 'auv_waves')
    t0 = inputs.events[0][0]
    evs = [(t, k, to_rclpy(bagio.IMU if k == 0 else bagio.MAG, m))
           for t, k, m in inputs.events if t - t0 <= seconds * 1e9]
    return evs, inputs


def test_clock_jumps_back_with_a_looped_bag(live):
    rosgraph = pytest.importorskip('rosgraph_msgs.msg')
    from estimator.core import EstimatorCore
    from estimator.params import load_settings

    fs, ns = load_settings([REPO_ROOT / 'config' / 'auv_waves.yaml'])
    lv = live(use_sim_time=True, world_frame=fs.world_frame, accel_noise=fs.accel_noise,
              diagnostics_period=0.2, qos_reliability='reliable')
    clock_pub = lv.side.create_publisher(rosgraph.Clock, '/clock', 10)
    assert lv.spin_until(lambda: clock_pub.get_subscription_count() > 0, 10.0)
    evs, _ = _bag_events(3.0)
    loop = evs + evs  # the bag played twice: the clock jumps back 3 s at the second pass
    clock = rosgraph.Clock()

    def tick(t):
        clock.clock.sec, clock.clock.nanosec = divmod(t, 1_000_000_000)
        clock_pub.publish(clock)

    marks = []
    for i, (t, kind, msg) in enumerate(loop):
        if i == len(evs):
            marks.append(time.monotonic())
        tick(t)
        if kind == 1:
            lv.mag_pub.publish(msg)
            lv.spin_for(0.002)
            continue
        n = len(lv.poses)
        lv.imu_pub.publish(msg)
        assert lv.spin_until(lambda: len(lv.poses) > n, 5.0), f'no estimate for stamp {t}'
        assert lv.poses[-1][0] == t
    lv.spin_for(0.3)
    # Every IMU message of both passes has its estimate, equal to the offline core's.
    core = EstimatorCore(lv.node.core.filter_settings, lv.node.core.node_settings)
    ref = []
    for t, kind, msg in loop:
        if kind == 1:
            core.on_mag(msg)
        else:
            ref.append((t, core.on_imu(msg).orientation))
    assert [p[0] for p in lv.poses] == [t for t, _ in ref]
    err = max(float(np.max(np.abs(np.subtract(p[1], q)))) for p, (_, q) in zip(lv.poses, ref))
    assert err <= 1e-9
    assert core.counters.get('time_jump_back') == 1
    # Diagnostics: WARN naming the jump once, then OK again; they kept coming after it.
    after = lv.diags_after(marks[0])
    warn = [d for d in after if 'time_jump_back 1' in d[2]]
    assert warn and warn[0][1] == WARN, [d[2] for d in after]
    assert after[-1][1] == OK and after[-1][3]['rejected_time_jump_back'] == '1', after[-1]


# --- the magnetometer goes quiet -------------------------------------------------------------

def _heading_deg(q):
    x, y, z, w = q
    return math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def test_magnetometer_quiet_warns_and_heading_sigma_grows(live):
    from estimator import metrics
    from estimator.params import load_settings

    fs, _ = load_settings([REPO_ROOT / 'config' / 'auv_waves.yaml'])
    lv = live(world_frame=fs.world_frame, accel_noise=fs.accel_noise, mag_timeout=0.5,
              diagnostics_period=0.1, qos_reliability='reliable')
    evs, inputs = _bag_events(8.0)
    truth = dict(zip(inputs.gt_stamps_ns.tolist(), inputs.gt_q))
    t0 = evs[0][0]
    quiet = (t0 + 4_000_000_000, t0 + 7_000_000_000)  # no magnetometer from 4 s to 7 s
    start = time.monotonic()
    phase = {}
    for t, kind, msg in evs:
        # Paced in wall time (the timeout is in the node's clock): 1 s of bag per 1 s.
        target = start + (t - t0) * 1e-9
        lv.spin_until(lambda: time.monotonic() >= target, 1.0)
        if kind == 1:
            if not quiet[0] <= t < quiet[1]:
                lv.mag_pub.publish(msg)
            continue
        for name, edge in (('quiet', quiet[0]), ('back', quiet[1])):
            if t >= edge and name not in phase:
                phase[name] = time.monotonic()
        n = len(lv.poses)
        lv.imu_pub.publish(msg)
        # Each estimate awaited (none lost to a full queue on a loaded machine).
        assert lv.spin_until(lambda: len(lv.poses) > n, 5.0), f'no estimate for stamp {t}'
    t_feed_end = time.monotonic()
    lv.spin_for(0.5)
    before = lv.diags_after(start + 2.0)
    before = [d for d in before if d[0] < phase['quiet']]
    assert before and before[-1][1] == OK, before[-1:]
    during = [d for d in lv.diags if phase['quiet'] + 0.7 < d[0] < phase['back']]
    assert len(during) >= 10 and all(d[1] == WARN for d in during), [d[2] for d in during]
    assert all('no magnetometer message for' in d[2] for d in during), during[0][2]
    sigma = [float(d[3]['heading_sigma_deg']) for d in during]
    assert all(b >= a for a, b in zip(sigma, sigma[1:])) and sigma[-1] > 1.05 * sigma[0], sigma
    assert float(before[-1][3]['heading_sigma_deg']) < sigma[0]
    # The heading is held by the gyro: its error at the end of the quiet stays as it was.
    poses = dict((t, q) for t, q, _ in lv.poses)
    stamps = sorted(poses)

    def heading_error(t):
        e = metrics.angle_errors(np.array([poses[t]]), np.array([truth[t]]))
        return math.degrees(float(e.heading[0]))

    at_quiet = max(s for s in stamps if s < quiet[0])
    at_end = max(s for s in stamps if s < quiet[1])
    assert abs(heading_error(at_end)) < abs(heading_error(at_quiet)) + 1.0, \
        (heading_error(at_quiet), heading_error(at_end))
    print(f'heading sigma {before[-1][3]["heading_sigma_deg"]} deg before, {sigma[0]:.4g} -> '
          f'{sigma[-1]:.4g} deg while quiet; heading error {heading_error(at_quiet):.3f} -> '
          f'{heading_error(at_end):.3f} deg')
    # The magnetometer back: OK again, the heading sigma down.
    back = [d for d in lv.diags if phase['back'] + 0.3 < d[0] < t_feed_end]
    assert back and back[-1][1] == OK, [d[2] for d in back]
    assert float(back[-1][3]['heading_sigma_deg']) < sigma[-1]


# --- the IMU rate halves ----------------------------------------------------------------------

def test_imu_rate_halving_is_reported(live):
    lv = live(process=True, use_mag=False, diagnostics_period=0.2)
    achieved = []
    sent = 0
    # 100 Hz, then 50 Hz: rates a node on a loaded machine still keeps up with (the rate is
    # measured in the node's clock as it takes the messages: a node that lags reports the
    # rate it manages). Each phase is longer than the 200-message window.
    for rate, seconds in ((100.0, 3.0), (50.0, 5.0)):
        t0 = time.monotonic()
        n = lv.stream(lv.imu_pub, seconds, rate)
        achieved.append(n / (time.monotonic() - t0))
        sent += n
        lv.spin_until(lambda: len(lv.poses) >= sent, 2.0)  # the node has caught up
        t_end = time.monotonic()
        assert lv.spin_until(lambda: lv.diags_after(t_end), 5.0)
        reported = float(lv.diags_after(t_end)[0][3]['imu_rate_hz'])
        # Measured over the last 200 messages (core.RATE_WINDOW): those of this rate.
        assert reported == pytest.approx(achieved[-1], rel=0.1), (rate, reported, achieved)
        assert reported == pytest.approx(rate, rel=0.15), (rate, reported, achieved)


# --- parameters from two clients at once, at 1 kHz -------------------------------------------

def publish(ns, rate, seconds):
    """Publish a still, level IMU at ``rate`` Hz for ``seconds`` s into ``ns`` (a process)."""
    import rclpy
    from sensor_msgs.msg import Imu

    rclpy.init()
    node = rclpy.create_node('live_faults_publisher', namespace=ns)
    pub = node.create_publisher(Imu, 'imu/data_raw', 100)
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    msg = Imu()
    msg.linear_acceleration.z = G
    period = 1.0 / rate
    t_start = time.monotonic()
    for k in range(int(rate * seconds)):
        wait = t_start + k * period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        msg.angular_velocity.z = 0.01 * math.sin(k * period)
        pub.publish(msg)
    print(int(rate * seconds), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def _change_set(client, k):
    """Return the k-th change set of a client: four values tied to (client, k), or an invalid one.

    Client A's sets have gyro_noise = accel_noise / 10, B's accel_noise / 20; every fifth set
    also has an invalid value (gyro_noise out of its range), so none of it may apply.
    """
    base = (0.1 if client == 'A' else 0.2) + 1e-4 * k
    if k % 5 == 4:
        return {'accel_noise': 0.9 + 1e-4 * k, 'max_dt': 5.0, 'mag_timeout': 9.0,
                'gyro_noise': -1.0}
    return {'accel_noise': base, 'gyro_noise': base / (10.0 if client == 'A' else 20.0),
            'max_dt': 1.0 + base, 'mag_timeout': 2.0 + base}


NAMES = ('accel_noise', 'gyro_noise', 'max_dt', 'mag_timeout')


def storm(ns, seconds, out_path):
    """Set parameters from two clients at once for ``seconds`` s, reading them too (a process).

    Writes ``{'applied': [...], 'rejected': [...], 'snapshots': [...]}`` (tuples of
    ``NAMES`` values) as JSON to ``out_path``.
    """
    import json

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter, parameter_value_to_python
    from rclpy.parameter_client import AsyncParameterClient

    rclpy.init()
    executor = SingleThreadedExecutor()
    clients = {}
    for c in 'AB':
        node = rclpy.create_node(f'live_faults_client_{c}')
        executor.add_node(node)
        clients[c] = AsyncParameterClient(node, f'{ns}/attitude_estimator')
    deadline = time.monotonic() + 60.0
    while not all(cl.services_are_ready() for cl in clients.values()):
        assert time.monotonic() < deadline, 'the parameter services did not come up'
        executor.spin_once(timeout_sec=0.05)
    applied, rejected, snapshots = [], [], []
    k = {c: 0 for c in clients}
    pending = {}
    get = None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end or pending or get is not None:
        for c, cl in clients.items():
            if c in pending and pending[c][0].done():
                fut, change = pending.pop(c)
                res = fut.result().result  # one result for the whole (atomic) set
                (applied if res.successful else rejected).append([change[n] for n in NAMES])
            if c not in pending and time.monotonic() < t_end:
                change = _change_set(c, k[c])
                k[c] += 1
                pending[c] = (cl.set_parameters_atomically(
                    [Parameter(n, value=v) for n, v in change.items()]), change)
        if get is not None and get.done():
            snapshots.append([parameter_value_to_python(v) for v in get.result().values])
            get = None
        if get is None and time.monotonic() < t_end:
            get = clients['A'].get_parameters(list(NAMES))
        executor.spin_once(timeout_sec=0.01)
    Path(out_path).write_text(json.dumps({'applied': applied, 'rejected': rejected,
                                          'snapshots': snapshots}))
    executor.shutdown()
    rclpy.try_shutdown()


def test_parameters_from_two_clients_at_1khz_are_all_or_nothing(live, tmp_path):
    import json

    lv = live(use_mag=False, diagnostics_period=0.5, max_dt=1.0, mag_timeout=1.0)
    core = lv.node.core
    seen = []  # the settings each IMU message was processed with (the node's thread)
    real_step_imu = core.step_imu

    def step_imu(*args, **kwargs):  # what both message paths run per IMU message
        fs, ns = core.filter.settings, core.node_settings
        seen.append((fs.accel_noise, fs.gyro_noise, ns.max_dt, ns.mag_timeout))
        return real_step_imu(*args, **kwargs)

    core.step_imu = step_imu
    start = (core.filter_settings.accel_noise, core.filter_settings.gyro_noise, 1.0, 1.0)
    env = dict(os.environ,
               PYTHONPATH=f'{REPO_ROOT}{os.pathsep}{os.environ.get("PYTHONPATH", "")}')
    out = tmp_path / 'storm.json'
    pub = subprocess.Popen([sys.executable, __file__, '--publish', NS, '1000', '20'], env=env,
                           stdout=subprocess.DEVNULL)
    clients = None
    try:
        # This thread only waits: the node's thread has the interpreter to itself.
        deadline = time.monotonic() + 60.0
        while len(seen) < 500:
            assert time.monotonic() < deadline and pub.poll() is None, \
                f'{len(seen)} IMU messages in 60 s (publisher exit code {pub.poll()})'
            time.sleep(0.05)
        clients = subprocess.Popen([sys.executable, __file__, '--storm', NS, '3', str(out)],
                                   env=env, stderr=subprocess.PIPE, text=True)
        # Counted from the storm's start: its set-up (discovery) included, a margin.
        n0 = len(seen)
        _, err = clients.communicate(timeout=120)
        assert clients.returncode == 0, err
        n_msgs = len(seen) - n0
    finally:
        for proc in (pub, clients):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    res = json.loads(out.read_text())
    applied = [start] + [tuple(r) for r in res['applied']]
    rejected = [tuple(r) for r in res['rejected']]
    snapshots = [tuple(r) for r in res['snapshots']]
    assert len(applied) >= 20 and len(rejected) >= 2, (len(applied), len(rejected))
    assert all(r[0] >= 0.9 for r in rejected)  # exactly the invalid sets were refused
    ok = set(applied)
    assert len(ok) == len(applied)  # distinct sets: a tuple seen names the set it came from
    print(f'{len(applied) - 1} change sets applied, {len(rejected)} refused, '
          f'{len(snapshots)} parameter reads, {n_msgs} IMU messages processed meanwhile')
    # What the filter ran with, message by message, and what the parameters showed: always
    # one whole applied set (or the start), never a mix and never part of a refused one.
    torn = [s for s in seen if s not in ok]
    assert not torn, torn[:5]
    torn = [s for s in snapshots if s not in ok]
    assert len(snapshots) >= 10 and not torn, torn[:5]
    # The storm ran while messages came in: 1 kHz sent, best effort (the node takes what it
    # can: about 1 kHz on an idle machine, a few hundred a second on a loaded one).
    assert n_msgs > 300, n_msgs
    assert len(set(seen[n0:])) > 5  # and the filter did see the changes


if __name__ == '__main__':
    if sys.argv[1:2] == ['--publish']:
        publish(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]))
    elif sys.argv[1:2] == ['--storm']:
        storm(sys.argv[2], float(sys.argv[3]), sys.argv[4])
