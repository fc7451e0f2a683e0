"""Live tests of the ROS 2 node ``attitude_estimator`` (real rclpy, DDS on loopback).

The package is built once with colcon into a temporary folder and the node is started from
``<install>/lib/estimator/attitude_estimator`` with ``--ros-args --params-file``, which is
what ``ros2 run estimator attitude_estimator`` starts. A test-side node feeds it a slice of a
bundled bag in lock step (each IMU message waits for its estimate, magnetometer messages go
out before the IMU message that follows them), so the node sees the messages in the replay's
order and its estimates must equal the offline replay's to 1e-9. Parameters are exercised
through ``rclpy.parameter_client.AsyncParameterClient`` (what ``ros2 param`` uses).

Everything runs in ROS domain ``DOMAIN_ID`` (the session's ``ROS_DOMAIN_ID``, which conftest,
``make test`` and ``.ci/run`` set), discovery on localhost only, and in a namespace of this pytest
process and node (``-r __ns:=...``: the topics are relative).
``NODE_TEST_BAG=<bag>`` runs the tests on another bag (IMU, magnetometer, ground truth);
``NODE_TEST_DOMAIN_ID`` sets the domain, ``NODE_TEST_EXECUTOR`` and ``NODE_TEST_MESSAGE_PATH``
the node's executor and message path of every test.
"""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import tarfile
import time

from conftest import write_bag_slice
import numpy as np
import pytest

from estimator import bag as bagio
from estimator.core import EstimatorCore
from estimator.params import load_settings
from estimator.replay import load_inputs, replay_bag

pytestmark = pytest.mark.ros

REPO_ROOT = Path(__file__).resolve().parents[1]
BAGS = (REPO_ROOT / 'bags' / 'auv_waves', REPO_ROOT / 'bags' / 'seed_reference')
DOMAIN_ID = int(os.environ.get('NODE_TEST_DOMAIN_ID', os.environ.get('ROS_DOMAIN_ID', '59')))
# Concurrent pytest sessions (several checkouts, CI) share the domain: each session's nodes
# live in namespaces of their own, so no session sees another's messages; and each node the
# session starts gets a namespace of its own too (``Harness.bind``): a reliable reader holds
# samples behind a lost one until the writer repairs it, and releases them when the writer
# goes away, so the outputs of a node stopped at the end of one test could otherwise reach
# the next test's subscriptions (two stray imu/data messages failed a full run once).
NS = f'/node_test_{os.getpid()}'
NODE_NAME = 'attitude_estimator'
SLICE_S = 12.0
# Ceiling of every wait on a condition (an estimate, a reply, a report): generous, for a
# loaded machine; a passing test waits only as long as the condition takes.
CEILING_S = 30.0
IMU, MAG = 0, 1
# NODE_TEST_EXECUTOR=single_threaded / NODE_TEST_MESSAGE_PATH=objects run every node test with
# the other executor / message path (the defaults are events / raw).
_PATH_OVERRIDES = {k: os.environ[f'NODE_TEST_{k.upper()}'] for k in ('executor', 'message_path')
                   if os.environ.get(f'NODE_TEST_{k.upper()}')}
EXCLUDED = {'.venv', '.git', 'build', 'install', 'log', 'bags', '__pycache__', '.pytest_cache'}


def _env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    return env


def _source_bag():
    extra = [Path(os.environ['NODE_TEST_BAG'])] if os.environ.get('NODE_TEST_BAG') else []
    for b in extra + list(BAGS):
        if (b / 'metadata.yaml').exists():
            return b
    pytest.skip(f'no bundled bag ({", ".join(str(b.name) for b in BAGS)}) in bags/')


def _world_frame(bag):
    from estimator.demo import bag_world_frame

    return bag_world_frame(bag) or 'enu'


# --- fixtures -------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def install(tmp_path_factory):
    """Build the package with colcon once; return the install prefix of ``estimator``."""
    root = tmp_path_factory.mktemp('colcon')
    src = root / 'src' / 'estimator'
    src.mkdir(parents=True)
    archive = root / 'src.tar'
    with tarfile.open(archive, 'w') as tar:
        for p in REPO_ROOT.iterdir():
            if p.name not in EXCLUDED:
                tar.add(p, arcname=p.name,
                        filter=lambda ti: None if '__pycache__' in ti.name else ti)
    with tarfile.open(archive) as tar:
        tar.extractall(src, filter='data')
    venv_bin = Path(sys.executable).parent
    colcon = venv_bin / 'colcon'
    if not colcon.exists():
        pytest.skip('colcon is not installed in the venv')
    env = _env()
    env['PATH'] = f'{venv_bin}{os.pathsep}{env.get("PATH", "")}'
    proc = subprocess.run(
        [str(colcon), 'build', '--base-paths', str(root / 'src'),
         '--build-base', str(root / 'build'), '--install-base', str(root / 'install')],
        cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = root / 'install' / 'estimator'
    assert (prefix / 'lib' / 'estimator' / 'attitude_estimator').exists()
    return prefix


@pytest.fixture(scope='module')
def bag_slice(tmp_path_factory):
    """Write the first ``SLICE_S`` s of the bundled bag as a bag; return (path, world_frame)."""
    source = _source_bag()
    out = write_bag_slice(source, tmp_path_factory.mktemp('slice') / 'slice', SLICE_S)
    return out, _world_frame(source)


@pytest.fixture(scope='module')
def events(bag_slice):
    """Return the slice's replay events ``[(stamp_ns, kind, rclpy message)]`` in stamp order."""
    from estimator.player import to_rclpy

    inputs = load_inputs(bag_slice[0])
    return [(t, kind, to_rclpy(bagio.IMU if kind == IMU else bagio.MAG, msg))
            for t, kind, msg in inputs.events]


@pytest.fixture(scope='module')
def context():
    """Return an rclpy context of this module's domain (no signal handlers)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


class Harness:
    """The test side: publishers into the node, subscribers of its outputs, clients."""

    def __init__(self, ctx):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter_client import AsyncParameterClient
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import Imu, MagneticField
        from std_srvs.srv import Trigger

        self.node = rclpy.create_node('node_test_harness', context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        self.trigger = Trigger
        self._types = (Imu, MagneticField, PoseStamped, AsyncParameterClient, Trigger,
                       QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self._pubs, self._subs = [], []
        self._count = 0
        self.bind(NS)

    def bind(self, ns):
        """Point the publishers, subscriptions and clients at the node of namespace ``ns``.

        The former ones are destroyed, so nothing a former node published reaches them.
        """
        imu_t, mag_t, pose_t, params_t, trigger_t, reliable = self._types
        for pub in self._pubs:
            self.node.destroy_publisher(pub)
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        for client in list(self.node.clients):
            self.node.destroy_client(client)
        self.ns = ns
        self.fqn = f'{ns}/{NODE_NAME}'
        self.imu_pub = self.node.create_publisher(imu_t, f'{ns}/imu/data_raw', reliable)
        self.mag_pub = self.node.create_publisher(mag_t, f'{ns}/imu/mag', reliable)
        self._pubs = [self.imu_pub, self.mag_pub]
        self._subs = [
            self.node.create_subscription(pose_t, f'{ns}/attitude/pose', self._on_pose,
                                          reliable),
            self.node.create_subscription(imu_t, f'{ns}/imu/data', self._on_imu_out, reliable)]
        self.params = params_t(self.node, self.fqn)
        self.reset_client = self.node.create_client(trigger_t, f'{self.fqn}/reset')
        self.clear()

    def fresh_namespace(self):
        """Bind to a namespace no node of this session has used; return it."""
        self._count += 1
        self.bind(f'{NS}_{self._count}')
        return self.ns

    def clear(self):
        self.poses = []
        self.frames = set()
        self.imu_out = []
        self.diags = []

    def _on_pose(self, msg):
        st = msg.header.stamp
        o = msg.pose.orientation
        self.frames.add(msg.header.frame_id)
        self.poses.append((st.sec * 1_000_000_000 + st.nanosec, (o.x, o.y, o.z, o.w)))

    def _on_imu_out(self, msg):
        self.imu_out.append(msg)

    def _on_diag(self, msg):
        for s in msg.status:
            if s.hardware_id == self.fqn:
                self.diags.append((time.monotonic(), s))

    def spin_until(self, predicate, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, seconds):
        self.spin_until(lambda: False, seconds)

    def wait_ready(self, proc, mag=True, timeout_s=CEILING_S):
        ok = self.spin_until(
            lambda: proc.poll() is not None or (
                self.imu_pub.get_subscription_count() > 0
                and (not mag or self.mag_pub.get_subscription_count() > 0)
                and self.node.count_publishers(f'{self.ns}/attitude/pose') > 0
                and self.params.services_are_ready()
                and self.reset_client.service_is_ready()), timeout_s)
        assert ok and proc.poll() is None, 'the node did not come up'
        wait_matched(self)

    def feed(self, evs, before_imu=None, published=None, pubs=None):
        """Publish ``evs`` in lock step; ``before_imu(i)`` runs before the i-th IMU message.

        :param published: ``f(i) -> bool``: whether the i-th IMU message gets an estimate
            published (default: every one); the others are not waited for.
        :param pubs: ``(imu publisher, magnetometer publisher)``; default the reliable ones.
        """
        imu_pub, mag_pub = pubs or (self.imu_pub, self.mag_pub)
        n_imu = 0
        for t, kind, msg in evs:
            if kind == MAG:
                mag_pub.publish(msg)
                # Give the magnetometer sample a head start over the next IMU sample.
                self.spin_for(0.002)
                continue
            if before_imu is not None:
                before_imu(n_imu)
            n = len(self.poses)
            imu_pub.publish(msg)
            if published is not None and not published(n_imu):
                self.spin_for(0.002)
                n_imu += 1
                continue
            assert self.spin_until(lambda: len(self.poses) > n, CEILING_S), \
                f'no estimate for the IMU message of stamp {t}'
            assert self.poses[-1][0] == t, (t, [p[0] for p in self.poses[-5:]], n)
            n_imu += 1

    def call(self, future, timeout_s=CEILING_S):
        assert self.spin_until(future.done, timeout_s), 'service call timed out'
        return future.result()

    def set(self, **values):
        from rclpy.parameter import Parameter

        return self.call(self.params.set_parameters(
            [Parameter(k, value=v) for k, v in values.items()])).results

    def get(self, *names):
        from rclpy.parameter import parameter_value_to_python

        res = self.call(self.params.get_parameters(list(names)))
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def reset(self):
        fut = self.reset_client.call_async(self.trigger.Request())
        return self.call(fut)

    def destroy(self):
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture(scope='module')
def harness(context):
    h = Harness(context)
    yield h
    h.destroy()


def _params_file(path, world_frame, **extra):
    """Write a parameter file; a value of None leaves the parameter at its default."""
    values = {'world_frame': world_frame, 'qos_reliability': 'reliable', **_PATH_OVERRIDES,
              **extra}
    lines = ['/**:', '  ros__parameters:']
    for k, v in values.items():
        if v is None:
            continue
        if isinstance(v, bool):
            v = 'true' if v else 'false'
        lines.append(f'    {k}: {v}')
    path.write_text('\n'.join(lines) + '\n')
    return path


class NodeProcess:
    """The node started from the colcon install, as ``ros2 run`` starts it."""

    def __init__(self, install, params_file, tmp_path, ns, extra_args=()):
        self.log_path = tmp_path / 'node.log'
        self.err_path = tmp_path / 'node.err'
        env = _env()
        site = next((install / 'lib').glob('python3*/site-packages'))
        env['PYTHONPATH'] = f'{site}{os.pathsep}{env.get("PYTHONPATH", "")}'
        self.cmd = [str(install / 'lib' / 'estimator' / 'attitude_estimator'), '--ros-args',
                    '--params-file', str(params_file), '-r', f'__ns:={ns}', *extra_args]
        self._out = open(self.log_path, 'w')
        self._err = open(self.err_path, 'w')
        self.proc = subprocess.Popen(self.cmd, env=env, stdout=self._out, stderr=self._err)

    def stop(self):
        """Send SIGINT; return (exit code, stderr text)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._out.close()
        self._err.close()
        return rc, self.err_path.read_text(errors='replace')


@pytest.fixture
def start_node(install, harness, tmp_path):
    """Return ``start(params_file) -> NodeProcess``; stop it cleanly at the end of the test."""
    started = []

    def start(params_file, extra_args=(), mag=True):
        node = NodeProcess(install, params_file, tmp_path, harness.fresh_namespace(),
                           extra_args)
        started.append(node)
        harness.wait_ready(node.proc, mag=mag)
        return node

    yield start
    for node in started:
        rc, err = node.stop()
        assert rc == 0, f'node exit code {rc}; stderr:\n{err}'
        assert 'Traceback' not in err, err


def _set_before(harness, index, **values):
    """Return a ``before_imu`` for ``Harness.feed``: set ``values`` before IMU ``index``."""
    def before_imu(i):
        if i == index:
            results = harness.set(**values)
            assert all(r.successful for r in results), [r.reason for r in results]

    return before_imu


def _q_close(a, b, tol=1e-9):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) <= tol


def _offline(evs, filter_settings, node_settings, changes_at=None, reset_at=None):
    """Run a fresh EstimatorCore over ``evs``; return {stamp: q}.

    :param changes_at: ``(i, {name: value})``: set_parameters before the i-th IMU message.
    :param reset_at: reset before the i-th IMU message.
    """
    core = EstimatorCore(filter_settings, node_settings)
    out, n_imu = {}, 0
    for t, kind, msg in evs:
        if kind == MAG:
            core.on_mag(msg)
            continue
        if changes_at is not None and n_imu == changes_at[0]:
            assert core.set_parameters(changes_at[1]) == (True, '')
        if reset_at is not None and n_imu == reset_at:
            core.reset()
        est = core.on_imu(msg)
        out[t] = est.orientation.copy()
        n_imu += 1
    return out


# --- tests ----------------------------------------------------------------------------------

def test_help_without_ros(install):
    env = _env()
    site = next((install / 'lib').glob('python3*/site-packages'))
    env['PYTHONPATH'] = str(site)
    env.pop('ROS_DOMAIN_ID')  # --help must not need ROS at all
    proc = subprocess.run([str(install / 'lib' / 'estimator' / 'attitude_estimator'), '--help'],
                          env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    for word in ('imu/data_raw', 'attitude/pose', '/diagnostics', '~/reset', 'accel_noise',
                 'm/s^2', 'a_matrix_block', 'qos_reliability'):
        assert word in proc.stdout


def test_invalid_params_file_exits_nonzero(install, tmp_path, bag_slice):
    params = _params_file(tmp_path / 'bad.yaml', bag_slice[1], a_matrix_block='diagonal')
    node = NodeProcess(install, params, tmp_path, f'{NS}_invalid')
    rc = node.proc.wait(timeout=30)
    _, err = node.stop()
    assert rc == 1
    assert 'a_matrix_block' in err and 'skew' in err and 'Traceback' not in err


def test_estimates_equal_replay(start_node, harness, events, bag_slice, tmp_path):
    slice_path, frame = bag_slice
    params = _params_file(tmp_path / 'p.yaml', frame, world_frame_id='odom_test')
    start_node(params)
    harness.feed(events)
    n_imu = sum(1 for e in events if e[1] == IMU)
    fs, ns = load_settings([params])
    ref = replay_bag(slice_path, filter_settings=fs, node_settings=ns)
    assert len(ref.stamps_ns) == n_imu == len(harness.poses)
    got = np.array([q for _, q in harness.poses])
    assert [t for t, _ in harness.poses] == [int(t) for t in ref.stamps_ns]
    err = float(np.max(np.abs(got - ref.q)))
    assert err <= 1e-9, f'max |q_node - q_replay| = {err:.3g}'
    assert harness.frames == {'odom_test'}
    # imu/data: the input with the estimate's orientation and covariance filled in.
    assert harness.spin_until(lambda: len(harness.imu_out) == n_imu, CEILING_S)
    imu_evs = [m for _, k, m in events if k == IMU]
    for out, inp, q in zip(harness.imu_out[::97], imu_evs[::97], ref.q[::97]):
        o = out.orientation
        assert _q_close((o.x, o.y, o.z, o.w), q)
        assert out.header.stamp == inp.header.stamp
        assert out.linear_acceleration == inp.linear_acceleration
        cov = np.asarray(out.orientation_covariance).reshape(3, 3)
        assert np.all(np.diag(cov) > 0) and np.allclose(cov, cov.T)


def test_runtime_parameters_take_effect(start_node, harness, events, bag_slice, tmp_path):
    _, frame = bag_slice
    params = _params_file(tmp_path / 'p.yaml', frame)
    start_node(params)
    fs, ns = load_settings([params])
    half = sum(1 for e in events if e[1] == IMU) // 2
    changes = {'a_matrix_block': 'zero', 'accel_noise': 2.0, 'gyro_noise': 0.02}

    harness.feed(events, before_imu=_set_before(harness, half, **changes))
    got = dict(harness.poses)
    plain = _offline(events, fs, ns)
    changed = _offline(events, fs, ns, changes_at=(half, changes))
    stamps = [t for t, _ in harness.poses]
    # The node follows the offline core with the same change at the same message ...
    assert all(_q_close(got[t], changed[t]) for t in stamps)
    # ... the state was kept (no re-initialisation, the first half is the plain run) ...
    assert all(_q_close(got[t], plain[t]) for t in stamps[:half])
    # ... and the change shows in the estimates after it.
    diff = max(np.max(np.abs(np.subtract(got[t], plain[t]))) for t in stamps[half:])
    assert diff > 1e-3
    assert harness.get(*changes) == changes


def _spin_sequence(world_frame, n=300, rate=3.0):
    """Return IMU events of a level body turning about the vertical at ``rate`` rad/s.

    Over ``n`` samples at 100 Hz the turn passes 180 degrees, where ``eta`` changes sign.
    """
    from sensor_msgs.msg import Imu

    up = -1.0 if world_frame == 'ned' else 1.0
    t0 = 1_800_000_000_000_000_000
    evs = []
    for k in range(n):
        m = Imu()
        t = t0 + k * 10_000_000
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t, 1_000_000_000)
        m.header.frame_id = 'imu_link'
        m.angular_velocity.z = up * rate if k >= 20 else 0.0
        m.linear_acceleration.z = up * 9.80665
        m.orientation_covariance[0] = -1.0
        evs.append((t, IMU, m))
    return evs


def test_sign_flip_at_runtime(start_node, harness, bag_slice, tmp_path):
    frame = bag_slice[1]
    params = _params_file(tmp_path / 'p.yaml', frame, use_mag=False)
    start_node(params, mag=False)
    fs, ns = load_settings([params])
    evs = _spin_sequence(frame)
    switch = 150

    harness.feed(evs, before_imu=_set_before(harness, switch, sign_flip=True))
    plain = _offline(evs, fs, ns)
    stamps = [t for t, _ in harness.poses]
    got = dict(harness.poses)
    assert len(stamps) == len(evs)
    # Without the flip the estimate's eta goes negative (before and after the switch) ...
    assert any(plain[t][3] < -0.1 for t in stamps[switch - 20:switch])
    assert any(plain[t][3] < -0.1 for t in stamps[switch:])
    # ... the node published those as they were until the switch, flipped after it.
    assert any(got[t][3] < -0.1 for t in stamps[:switch])
    assert all(got[t][3] >= 0.0 for t in stamps[switch:])
    for t in stamps:
        assert min(np.max(np.abs(np.subtract(got[t], plain[t]))),
                   np.max(np.abs(np.add(got[t], plain[t])))) <= 1e-9
    assert harness.get('sign_flip') == {'sign_flip': True}
    # use_mag switched on at run time: the node subscribes to the magnetometer then.
    assert harness.mag_pub.get_subscription_count() == 0
    (result,) = harness.set(use_mag=True)
    assert result.successful, result.reason
    assert harness.spin_until(lambda: harness.mag_pub.get_subscription_count() > 0, CEILING_S)


def test_readme_parameter_table_is_current():
    from estimator.node import parameter_table

    readme = (REPO_ROOT / 'README.md').read_text()
    begin, end = '<!-- parameter-table:begin -->', '<!-- parameter-table:end -->'
    assert begin in readme and end in readme
    table = readme.split(begin, 1)[1].split(end, 1)[0].strip()
    assert table == parameter_table(), (
        'README.md parameter table is stale: replace it with the output of '
        '`.venv/bin/python -m estimator.node --parameter-table`')


def test_invalid_parameters_rejected(start_node, harness, bag_slice, tmp_path):
    from rcl_interfaces.msg import ParameterType

    params = _params_file(tmp_path / 'p.yaml', bag_slice[1])
    start_node(params)
    before = harness.get('gyro_noise', 'a_matrix_block', 'accel_noise', 'world_frame',
                         'qos_reliability')
    cases = [({'gyro_noise': -1.0}, 'gyro_noise'),
             ({'a_matrix_block': 'diagonal'}, 'a_matrix_block'),
             ({'accel_noise': math.nan}, 'accel_noise'),
             ({'accel_noise': 'big'}, ''),
             ({'world_frame': 'enu' if bag_slice[1] != 'enu' else 'ned'}, 'world_frame'),
             ({'qos_reliability': 'best_effort'}, 'qos_reliability')]
    for change, name in cases:
        (result,) = harness.set(**change)
        assert not result.successful, change
        assert name in result.reason, (change, result.reason)
    (result,) = harness.set(a_matrix_block='diagonal')
    assert 'skew' in result.reason and 'zero' in result.reason
    assert harness.get(*before) == before

    names = ['gyro_noise', 'accel_noise', 'world_frame', 'qos_reliability', 'a_matrix_block',
             'sign_flip']
    desc = {d.name: d for d in harness.call(harness.params.describe_parameters(names))
            .descriptors}
    assert desc['gyro_noise'].type == ParameterType.PARAMETER_DOUBLE
    (rng,) = desc['gyro_noise'].floating_point_range
    assert (rng.from_value, rng.to_value) == (0.0, 10.0)
    assert 'rad/s' in desc['gyro_noise'].description
    assert desc['accel_noise'].floating_point_range[0].from_value > 0.0
    assert desc['world_frame'].read_only and desc['qos_reliability'].read_only
    assert not desc['gyro_noise'].read_only and not desc['sign_flip'].read_only
    assert 'skew' in desc['a_matrix_block'].additional_constraints
    assert desc['sign_flip'].type == ParameterType.PARAMETER_BOOL


def test_diagnostics_timeout_and_reset(start_node, harness, events, bag_slice, tmp_path):
    params = _params_file(tmp_path / 'p.yaml', bag_slice[1], input_timeout=0.4,
                          diagnostics_period=0.1)
    start_node(params)
    fs, ns = load_settings([params])
    first = [i for i, e in enumerate(events) if e[1] == IMU][200]
    harness.feed(events[:first])
    t_stop = time.monotonic()
    assert harness.spin_until(lambda: any(s.level == b'\x02' and t > t_stop + 0.4
                                          for t, s in harness.diags), CEILING_S)
    levels = [s.level for _, s in harness.diags]
    assert b'\x00' in levels and levels[-1] == b'\x02'
    ok = [s for t, s in harness.diags if s.level == b'\x00'][-1]
    values = {kv.key: kv.value for kv in ok.values}
    assert ok.name == f'{harness.fqn.lstrip("/")}: filter'  # the full name: instances apart
    trace = float(values['covariance_trace'])
    assert math.isfinite(trace) and 0.0 < trace < ns.trace_warn_threshold
    err = harness.diags[-1][1]
    assert 'IMU' in err.message

    response = harness.reset()
    assert response.success and response.message
    n_before = len(harness.poses)
    rest = events[first:first + 400]
    harness.feed(rest)
    got = harness.poses[n_before:]
    # After the reset the node initialises again: a fresh core over the rest matches.
    fresh = _offline(rest, fs, ns)
    assert len(got) == len(fresh) > 0
    assert all(_q_close(q, fresh[t]) for t, q in got)
    # ... and not the uninterrupted run (whose state carried on).
    carried = _offline(events[:first + 400], fs, ns)
    assert not _q_close(got[0][1], carried[got[0][0]], tol=1e-6)


def test_sigint_exits_cleanly(install, harness, bag_slice, tmp_path):
    params = _params_file(tmp_path / 'p.yaml', bag_slice[1])
    node = NodeProcess(install, params, tmp_path, harness.fresh_namespace())
    harness.wait_ready(node.proc)
    t0 = time.monotonic()
    rc, err = node.stop()
    assert rc == 0 and 'Traceback' not in err, err
    assert time.monotonic() - t0 < 9.0  # before stop() kills it (10 s), even under load


def wait_matched(h, timeout_s=CEILING_S):
    """Wait until the harness's output subscriptions are matched with the node's publishers.

    ``wait_ready`` sees the node's publishers in the graph; under load the first estimates
    can still be lost to a subscription not yet matched (reliable, volatile).
    """
    subs = [s for s in h.node.subscriptions if not s.topic_name.endswith('diagnostics')]
    assert h.spin_until(lambda: all(s.get_publisher_count() > 0 for s in subs), timeout_s), \
        'the outputs of the node did not match'
    # The node's writers match the harness's readers on their own time (0.2 s was not always
    # enough under load): wait for the node's diagnostics to count the harness's readers.
    assert h.spin_until(lambda: _node_sees_outputs_matched(h), timeout_s), \
        'the node did not see its outputs subscribed'


def _missing(expect, msgs):
    """Describe how the stamps of ``msgs`` differ from ``expect`` (int ns), for a failure."""
    got = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs]
    gone = [i for i, t in enumerate(expect) if t not in set(got)]
    extra = [t for t in got if t not in set(expect)]
    return f'{len(got)} of {len(expect)}; missing indices {gone[:10]}; unexpected {extra[:5]}'


def _node_sees_outputs_matched(h):
    for _, s in reversed(h.diags):
        values = {kv.key: kv.value for kv in s.values}
        return (int(values.get('pose_subscribers', 0)) > 0
                and int(values.get('imu_subscribers', 0)) > 0)
    return False


def _imu_indices(evs):
    return [i for i, e in enumerate(evs) if e[1] == IMU]


def test_default_best_effort_qos_takes_a_sensor_data_publisher(start_node, harness, events,
                                                               bag_slice, tmp_path):
    """Run the node with the default QoS (best effort) fed by best-effort publishers.

    An IMU driver publishes with the sensor-data profile (best effort): it reaches only a
    best-effort subscription. The harness's other publishers are reliable, so this test feeds
    through publishers of its own.
    """
    from rclpy.qos import qos_profile_sensor_data, ReliabilityPolicy
    from sensor_msgs.msg import Imu, MagneticField

    _, frame = bag_slice
    params = _params_file(tmp_path / 'p.yaml', frame, qos_reliability=None,
                          diagnostics_period=0.1)
    start_node(params)
    fs, ns = load_settings([params])
    assert ns.qos_reliability == 'best_effort'  # the default, what users run
    for topic in ('imu/data_raw', 'imu/mag'):
        infos = harness.node.get_subscriptions_info_by_topic(f'{harness.ns}/{topic}')
        assert [i.qos_profile.reliability for i in infos] == [ReliabilityPolicy.BEST_EFFORT]
    imu_pub = harness.node.create_publisher(Imu, f'{harness.ns}/imu/data_raw',
                                            qos_profile_sensor_data)
    mag_pub = harness.node.create_publisher(MagneticField, f'{harness.ns}/imu/mag',
                                            qos_profile_sensor_data)
    try:
        assert harness.spin_until(lambda: imu_pub.get_subscription_count() > 0
                                  and mag_pub.get_subscription_count() > 0, CEILING_S), \
            'the node does not take best-effort (sensor data) input'
        part = events[:_imu_indices(events)[300]]
        # Best effort drops what a reader not yet matched would get: send the first IMU and
        # magnetometer messages until the node has taken both, then reset it.
        imu0 = next(e for e in part if e[1] == IMU)
        mag0 = next(e for e in part if e[1] == MAG)

        def taken():
            mags = [int(kv.value) for _, st in harness.diags for kv in st.values
                    if kv.key == 'mag_messages']
            return any(t == imu0[0] for t, _ in harness.poses) and any(m > 0 for m in mags)

        deadline = time.monotonic() + CEILING_S
        while not taken():
            assert time.monotonic() < deadline, 'best-effort messages never reached the node'
            mag_pub.publish(mag0[2])
            imu_pub.publish(imu0[2])
            harness.spin_until(taken, 0.3)
        assert harness.reset().success
        harness.clear()
        harness.feed(part, pubs=(imu_pub, mag_pub))
        ref = _offline(part, fs, ns)
        assert [t for t, _ in harness.poses] == list(ref)
        assert all(_q_close(q, ref[t]) for t, q in harness.poses)
    finally:
        harness.node.destroy_publisher(imu_pub)
        harness.node.destroy_publisher(mag_pub)


def test_use_mag_off_and_diagnostics_period_at_run_time(start_node, harness, events,
                                                        bag_slice, tmp_path):
    _, frame = bag_slice
    params = _params_file(tmp_path / 'p.yaml', frame, diagnostics_period=5.0)
    start_node(params)
    fs, ns = load_settings([params])
    part = events[:_imu_indices(events)[300]]
    switch = 150

    harness.feed(part, before_imu=_set_before(harness, switch, use_mag=False))
    # From the switch on the magnetometer is ignored: the node equals a core that never got
    # the magnetometer messages sent after the switch (and no parameter change at all).
    kept, n_imu = [], 0
    for e in part:
        if e[1] == MAG and n_imu > switch:
            continue
        n_imu += e[1] == IMU
        kept.append(e)
    without_mag = _offline(kept, fs, ns)
    plain = _offline(part, fs, ns)
    stamps = [t for t, _ in harness.poses]
    assert stamps == list(plain)
    assert all(_q_close(q, without_mag[t]) for t, q in harness.poses)
    assert max(np.max(np.abs(np.subtract(without_mag[t], plain[t])))
               for t in stamps[switch + 1:]) > 1e-3  # the magnetometer did matter
    assert harness.get('use_mag') == {'use_mag': False}

    # diagnostics_period at run time: from 5 s to 0.05 s, reports come at once and often ...
    t_set = time.monotonic()
    (result,) = harness.set(diagnostics_period=0.05)
    assert result.successful, result.reason
    assert harness.spin_until(lambda: sum(t > t_set for t, _ in harness.diags) >= 10,
                              CEILING_S), \
        'diagnostics_period changed to 0.05 s, but reports did not come faster'
    values = {kv.key: kv.value for kv in harness.diags[-1][1].values}
    assert values['use_mag'].lower() == 'false'
    # ... and back to 5 s: at most the one already due in the next second.
    (result,) = harness.set(diagnostics_period=5.0)
    assert result.successful, result.reason
    t_set = time.monotonic()
    harness.spin_for(1.0)
    assert sum(t > t_set for t, _ in harness.diags) <= 1


def _rss_kib(pid):
    """Return the resident set size of process ``pid`` in KiB (Linux ``/proc``)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    raise AssertionError(f'no VmRSS for process {pid}')


NODE_RSS_WARMUP = 300
NODE_RSS_MESSAGES = 2000
NODE_RSS_GROWTH_KIB = 1536  # a leak of 800 bytes per message shows (measured: 16 KiB)


def test_node_memory_stays_flat_over_a_long_run(start_node, harness, bag_slice, tmp_path):
    """Feed a stationary IMU stream with a window of messages in flight; RSS stays flat."""
    if not Path(f'/proc/{os.getpid()}/status').exists():
        pytest.skip('needs Linux /proc')
    from sensor_msgs.msg import Imu

    frame = bag_slice[1]
    params = _params_file(tmp_path / 'p.yaml', frame, use_mag=False)
    node = start_node(params, mag=False)
    up = -1.0 if frame == 'ned' else 1.0
    msg = Imu()
    msg.header.frame_id = 'imu_link'
    msg.linear_acceleration.z = up * 9.80665
    msg.angular_velocity.x = 0.01
    msg.orientation_covariance[0] = -1.0
    t0 = 1_800_000_000_000_000_000
    window = 40  # fewer than the node's queue (50): nothing is dropped

    def feed(k0, n):
        for k in range(k0, k0 + n):
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t0 + k * 10_000_000,
                                                                    1_000_000_000)
            assert harness.spin_until(lambda: len(harness.poses) >= k - window, CEILING_S), k
            harness.imu_pub.publish(msg)
        assert harness.spin_until(lambda: len(harness.poses) == k0 + n, CEILING_S)

    feed(0, NODE_RSS_WARMUP)
    before = _rss_kib(node.proc.pid)
    feed(NODE_RSS_WARMUP, NODE_RSS_MESSAGES)
    after = _rss_kib(node.proc.pid)
    print(f'node RSS {before} KiB after {NODE_RSS_WARMUP} messages, {after} KiB after '
          f'{NODE_RSS_MESSAGES} more')
    assert after - before < NODE_RSS_GROWTH_KIB, (before, after)
    assert [t for t, _ in harness.poses] == [t0 + k * 10_000_000 for k in range(
        NODE_RSS_WARMUP + NODE_RSS_MESSAGES)]
    # Nothing of this run left in flight for the next test's harness (its imu/data too).
    assert harness.spin_until(
        lambda: len(harness.imu_out) == NODE_RSS_WARMUP + NODE_RSS_MESSAGES, CEILING_S)


def _outputs(h):
    """Return the harness's recorded outputs as comparable tuples (poses, imu/data)."""
    imu = [(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id,
            (m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w),
            tuple(m.orientation_covariance), tuple(m.angular_velocity_covariance),
            (m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z))
           for m in h.imu_out]
    return list(h.poses), sorted(h.frames), imu


def test_raw_and_object_paths_publish_identical_outputs(start_node, harness, events,
                                                        bag_slice, tmp_path):
    frame = bag_slice[1]
    evs = events[:1200]
    n_imu = sum(1 for e in evs if e[1] == IMU)
    got = {}
    for path, executor in (('objects', 'single_threaded'), ('raw', 'events')):
        params = _params_file(tmp_path / f'{path}.yaml', frame, message_path=path,
                              executor=executor, world_frame_id='odom_test')
        node = start_node(params)
        wait_matched(harness)
        harness.feed(evs)
        assert harness.spin_until(lambda: len(harness.imu_out) == n_imu, CEILING_S)
        got[path] = _outputs(harness)
        rc, err = node.stop()
        assert rc == 0 and 'Traceback' not in err, err
        assert f'message_path={path}' in node.log_path.read_text() + err
    assert len(got['raw'][0]) == n_imu > 100
    assert got['raw'] == got['objects']


def _big_endian(msg):
    """Return the big-endian CDR bytes of an rclpy Imu."""
    v = msg.angular_velocity
    a = msg.linear_acceleration
    t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    m = bagio.imu_msg(t, msg.header.frame_id, (v.x, v.y, v.z), (a.x, a.y, a.z),
                      gyro_cov=list(msg.angular_velocity_covariance),
                      accel_cov=list(msg.linear_acceleration_covariance))
    return bytes(bagio.TYPESTORE.serialize_cdr(m, bagio.IMU, little_endian=False))


def test_raw_path_survives_garbage_and_reads_big_endian(start_node, harness, events,
                                                        bag_slice, tmp_path):
    params = _params_file(tmp_path / 'p.yaml', bag_slice[1], diagnostics_period=0.1,
                          message_path='raw')
    node = start_node(params)
    fs, ns = load_settings([params])
    evs = list(events[:600])
    imu_at = [i for i, e in enumerate(evs) if e[1] == IMU]
    k = imu_at[100]
    evs[k] = (evs[k][0], IMU, _big_endian(evs[k][2]))
    rng = np.random.default_rng(7)
    good = bagio.serialize(bagio.imu_msg(1, 'imu', [0.0, 0.0, 0.0], [0.0, 0.0, 9.8]))
    # Not b'': an empty payload on a reliable Fast DDS writer stalls that writer's stream
    # (the reader never gets it, nor anything after it), whatever the subscriber does.
    garbage = [b'\x00', good[:40], good[:100], bytes(rng.integers(0, 256, 324, dtype=np.uint8)),
               b'\x00\x01\x00\x00' + bytes(rng.integers(0, 256, 500, dtype=np.uint8))]
    sent = {'imu': 0, 'mag': 0}

    def before_imu(i):
        if i in (50, 150):
            for raw in garbage:
                harness.imu_pub.publish(raw)
                harness.mag_pub.publish(raw)
                sent['imu'] += 1
                sent['mag'] += 1

    harness.feed(evs, before_imu=before_imu)
    want = _offline(events[:600], fs, ns)
    assert len(harness.poses) == len(want)
    assert all(_q_close(q, want[t]) for t, q in harness.poses)

    def counts():
        for _, s in reversed(harness.diags):
            return {kv.key: kv.value for kv in s.values}
        return {}
    expect = {'imu_undecodable': str(sent['imu']), 'mag_undecodable': str(sent['mag']),
              'imu_fallback': '1', 'mag_fallback': '0', 'message_path': 'raw'}
    assert harness.spin_until(
        lambda: all(counts().get(key) == v for key, v in expect.items()), CEILING_S), counts()
    # Logged at most once per log_throttle_period (5 s): one line per batch at most.
    assert harness.spin_until(lambda: 'undecodable message(s) dropped' in (
        node.err_path.read_text() + node.log_path.read_text()), 5.0)
    text = node.err_path.read_text() + node.log_path.read_text()
    assert 1 <= text.count('undecodable message(s) dropped') <= 2, text


def test_publish_decimation(start_node, harness, events, bag_slice, tmp_path):
    params = _params_file(tmp_path / 'p.yaml', bag_slice[1], publish_every_n=4,
                          diagnostics_period=0.1)
    start_node(params)
    wait_matched(harness)
    fs, ns = load_settings([params])
    evs = events[:1500]
    imu_stamps = [t for t, kind, _ in evs if kind == IMU]
    half = len(imu_stamps) // 2

    def last_values():
        for _, s in reversed(harness.diags):
            return {kv.key: kv.value for kv in s.values}
        return {}

    def before_imu(i):
        if i == half:
            # The IMU messages not waited for are all filtered before the change (the
            # parameter service and the topic are separate channels).
            assert harness.spin_until(
                lambda: last_values().get('imu_messages') == str(i), CEILING_S)
            (result,) = harness.set(publish_every_n=1)
            assert result.successful, result.reason

    harness.feed(evs, before_imu, published=lambda i: i >= half or i % 4 == 0)
    # Every 4th estimate, then every one; each equals the estimate of a run that filtered
    # every sample.
    expect = imu_stamps[:half][::4] + imu_stamps[half:]
    assert harness.spin_until(lambda: len(harness.poses) == len(expect), CEILING_S)
    assert [t for t, _ in harness.poses] == expect
    want = _offline(evs, fs, ns)
    assert all(_q_close(q, want[t]) for t, q in harness.poses)
    assert harness.spin_until(lambda: len(harness.imu_out) == len(expect), CEILING_S), \
        _missing(expect, harness.imu_out)
    assert harness.spin_until(
        lambda: last_values().get('published') == str(len(expect)), CEILING_S)
    # ... and once the input stops, a period with nothing published.
    assert harness.spin_until(lambda: float(last_values()['publish_rate']) == 0.0, CEILING_S)
    rates = [float({kv.key: kv.value for kv in s.values}['publish_rate'])
             for _, s in harness.diags]
    assert any(r > 0.0 for r in rates)
    # The diagnostics timer made anew at run time keeps running (on either executor).
    (result,) = harness.set(diagnostics_period=0.05)
    assert result.successful, result.reason
    n = len(harness.diags)
    assert harness.spin_until(lambda: len(harness.diags) >= n + 10, CEILING_S)
