"""The live node over loopback: drops, latency publish -> ``attitude/pose``, CPU, highest rate.

Runs ``python -m estimator.node`` once per configuration (``--configs``, default the old
``objects`` message path on the ``single_threaded`` executor and the new ``raw`` path on the
``events`` executor), side by side in one run (loopback DDS: ``ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST``, a domain id and a namespace of its own). For each configuration and rate a
publisher process sends synthetic ``sensor_msgs/Imu`` at the IMU rate and
``sensor_msgs/MagneticField`` at a tenth of it (1 kHz + 100 Hz first), each stamped with its
publish time (``time.time_ns()``) and sent as CDR bytes, so that the publisher keeps up at high
rates. This process subscribes to the node's ``attitude/pose`` (raw, the stamp read from the
bytes) and measures:

- **dropped**: IMU messages published in the measured window without a pose back;
- **latency**: receipt time minus stamp, p50 / p99 / max, in ms (same machine, same clock);
- **CPU**: the node process's user + system time over the window (``/proc/<pid>/stat``), in %
  of one core;
- after the main run, a ramp (``--ramp`` rates, ``--ramp-duration`` s each) to the highest
  rate with no drop.

Usage::

    .venv/bin/python benchmarks/bench_node.py [--duration 60] [--ramp 2000 3000 4000]
        [--configs objects:single_threaded raw:events]

Targets (issue 20, 1 kHz + 100 Hz for 60 s): 0 drops, p99 <= 1 ms, node CPU <= 20 % of a core;
highest rate without drops >= 5 kHz.
"""

import argparse
import json
import math
import os
from pathlib import Path
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator.interrupt import stop_process  # noqa: E402
from estimator.settings import QOS_RELIABILITIES  # noqa: E402

WARMUP_S = 1.0  # published before the measured window (node start-up, discovery)
TAIL_S = 1.0  # waited after the last message for the last poses
_STAMP = struct.Struct('<iI')


def _ros_env(domain_id):
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONPATH'] = f'{REPO}{os.pathsep}{env.get("PYTHONPATH", "")}'
    return env


def start_node(domain_id, name):
    """Start ``python -m estimator.node`` (defaults) in a namespace of its own, with rclpy.

    Sets this process's DDS environment (loopback, ``domain_id``) and calls ``rclpy.init()``
    (``bench_soak.py`` uses it).

    :param domain_id: ROS_DOMAIN_ID of the run.
    :param name: namespace prefix; the namespace is ``/<name>_<pid>``.
    :returns: ``(node process, namespace, environment of the run)``.
    """
    env = _ros_env(domain_id)
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    ns = f'/{name}_{os.getpid()}'
    import rclpy

    rclpy.init()
    node = subprocess.Popen([sys.executable, '-m', 'estimator.node', '--ros-args',
                             '-r', f'__ns:={ns}'], env=env, cwd=str(REPO))
    return node, ns, env


def stop_node(node):
    """Stop the node process (SIGINT; killed after 10 s) and rclpy; return its exit code."""
    import rclpy

    rc, _ = stop_process(node)
    rclpy.try_shutdown()
    return rc


def _cpu_seconds(pid):
    """Return user + system CPU time of process ``pid`` in s (``/proc/<pid>/stat``)."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


# --- publisher process -----------------------------------------------------------------------

# The synthetic motion: a swing about a fixed tilted axis, angle SWING_RAD * sin(2 pi f t), so
# that the gyro, the accelerometer (gravity's reaction, world z up) and the magnetometer (a
# world-fixed field, tesla) agree, as a real sensor's do: the node's gates see no outlier and
# every update runs, which is what a vehicle costs.
SWING_AXIS = (0.6, 0.0, 0.8)
SWING_RAD, SWING_HZ = 0.5, 0.2
GRAVITY_UP = (0.0, 0.0, 9.80665)
FIELD = (0.0, 2.7e-5, -4.2e-5)


def _swing(t):
    """Return (body rate (rad/s, 3), angle (rad)) of the swing at ``t`` (s)."""
    w = 2.0 * math.pi * SWING_HZ
    rate = SWING_RAD * w * math.cos(w * t)
    return tuple(rate * a for a in SWING_AXIS), SWING_RAD * math.sin(w * t)


def _to_body(angle, v):
    """Return the world vector ``v`` in the body frame turned by ``angle`` about the axis.

    Rodrigues' formula for the rotation by -angle: v c - (a x v) s + a (a . v)(1 - c).
    """
    ax, ay, az = SWING_AXIS
    c, s = math.cos(angle), math.sin(angle)
    cx, cy, cz = ay * v[2] - az * v[1], az * v[0] - ax * v[2], ax * v[1] - ay * v[0]
    d = (ax * v[0] + ay * v[1] + az * v[2]) * (1.0 - c)
    return (v[0] * c - cx * s + ax * d, v[1] * c - cy * s + ay * d, v[2] * c - cz * s + az * d)


def publish(ns, rate, duration, out_path, mag_every=10):
    """Publish IMU at ``rate`` Hz (and mag every ``mag_every``-th) for warm-up + ``duration``.

    The messages go out as CDR bytes (``bag.encode_stamped`` templates, the stamp and the gyro
    packed in per message). Writes ``{'stamps': [...], 'late': n, 'elapsed': s}`` as JSON to
    ``out_path``: the stamps (ns) of the IMU messages in the measured window.
    """
    import struct

    import rclpy
    from sensor_msgs.msg import Imu, MagneticField

    from estimator import bag as bagio

    rclpy.init()
    node = rclpy.create_node('bench_publisher', namespace=ns)
    imu_pub = node.create_publisher(Imu, 'imu/data_raw', 100)
    mag_pub = node.create_publisher(MagneticField, 'imu/mag', 100)
    deadline = time.monotonic() + 20.0
    while imu_pub.get_subscription_count() == 0 or mag_pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit('publisher: the node did not subscribe within 20 s')
        time.sleep(0.05)
    time.sleep(0.5)
    imu_vals = [0.0] * 37
    imu_vals[3] = 1.0  # orientation w
    imu_vals[4] = -1.0  # orientation_covariance[0]: no orientation
    mag_vals = [0.0] * 12
    imu_t = bytearray(bagio.encode_stamped([0], 'imu', [imu_vals], bagio.IMU)[0])
    mag_t = bytearray(bagio.encode_stamped([0], 'imu', [mag_vals], bagio.MAG)[0])
    stamp = struct.Struct('<iI')
    gyro_at = len(imu_t) - 8 * (37 - 13)  # angular_velocity: values 13..15
    accel_at = len(imu_t) - 8 * (37 - 25)  # linear_acceleration: values 25..27
    mag_at = len(mag_t) - 8 * (12 - 0)  # magnetic_field: values 0..2
    vec = struct.Struct('<3d')
    period = 1.0 / rate
    n_warm = int(round(WARMUP_S * rate))
    n = n_warm + int(round(duration * rate))
    stamps = []
    late = 0
    t_start = time.monotonic() + 0.01
    for k in range(n):
        target = t_start + k * period
        wait = target - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        elif wait < -period:
            late += 1
        t = time.time_ns()
        sec, nsec = divmod(t, 1_000_000_000)
        rate_body, turn = _swing(k * period)
        if k % mag_every == 0:
            stamp.pack_into(mag_t, 4, sec, nsec)
            vec.pack_into(mag_t, mag_at, *_to_body(turn, FIELD))
            mag_pub.publish(bytes(mag_t))
        stamp.pack_into(imu_t, 4, sec, nsec)
        vec.pack_into(imu_t, gyro_at, *rate_body)
        vec.pack_into(imu_t, accel_at, *_to_body(turn, GRAVITY_UP))
        imu_pub.publish(bytes(imu_t))
        if k >= n_warm:
            stamps.append(t)
    Path(out_path).write_text(json.dumps({'stamps': stamps, 'late': late,
                                          'elapsed': time.monotonic() - t_start}))
    node.destroy_node()
    rclpy.try_shutdown()


# --- measuring process -----------------------------------------------------------------------

class PoseListener:
    """Subscribe to ``<ns>/attitude/pose``; record (stamp ns, receipt ns) of every pose.

    Spun by an EventsExecutor (``spin_once`` with a timeout, see ``node_io.spin``): the
    SingleThreadedExecutor takes about 200 us of CPU per message, a core at 5 kHz, which made
    this process, not the node, the limit of the ramp.
    """

    def __init__(self, ns, reliability='reliable'):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import HistoryPolicy, QoSProfile

        from estimator import node_io

        self.node = rclpy.create_node('bench_listener', namespace=ns)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=node_io.reliability_policy(reliability))
        self.records = []
        self.sub = self.node.create_subscription(PoseStamped, 'attitude/pose', self._on_pose,
                                                 qos, raw=True)
        self.executor = node_io.make_executor('events')
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on_pose(self, data):
        now = time.time_ns()
        sec, nanosec = _STAMP.unpack_from(data, 4)  # after the CDR encapsulation header
        self.records.append((sec * 1_000_000_000 + nanosec, now))

    def _spin(self):
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def take(self):
        """Return and clear the records as an (n, 2) int64 array."""
        rec, self.records = self.records, []
        return np.array(rec, dtype=np.int64).reshape(-1, 2)

    def close(self):
        self._stop = True
        self.thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()


def run_rate(listener, node_pid, ns, rate, duration, env, tmp):
    """Publish at ``rate`` for ``duration`` s; return the figures of the measured window."""
    out = Path(tmp) / f'pub_{rate}.json'
    cmd = [sys.executable, __file__, '--publish', ns, str(rate), str(duration), str(out)]
    listener.take()
    pub = subprocess.Popen(cmd, env=env)
    # CPU of the node over the measured window (the publisher's warm-up excluded).
    time.sleep(0.5 + WARMUP_S)
    cpu0, wall0, ns0 = _cpu_seconds(node_pid), time.monotonic(), time.time_ns()
    rc = pub.wait()
    cpu1, wall1, ns1 = _cpu_seconds(node_pid), time.monotonic(), time.time_ns()
    time.sleep(TAIL_S)
    if rc != 0:
        raise RuntimeError(f'publisher exited with {rc}')
    sent = json.loads(out.read_text())
    stamps = np.array(sent['stamps'], dtype=np.int64)
    rec = listener.take()
    got = np.isin(stamps, rec[:, 0]) if len(rec) else np.zeros(len(stamps), bool)
    inside = rec[np.isin(rec[:, 0], stamps)] if len(rec) else rec
    lat_ms = (inside[:, 1] - inside[:, 0]) * 1e-6 if len(inside) else np.array([np.nan])
    return {
        'rate': rate, 'sent': len(stamps), 'received': int(got.sum()),
        'dropped': int((~got).sum()),
        'achieved_rate': len(stamps) / max(sent['elapsed'] - WARMUP_S, 1e-9),
        'publisher_late': sent['late'],
        'p50_ms': float(np.percentile(lat_ms, 50)), 'p99_ms': float(np.percentile(lat_ms, 99)),
        'max_ms': float(np.max(lat_ms)),
        'cpu_percent': 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        # Node CPU per pose received in the CPU window (a tenth of a magnetometer message
        # included): less dependent on the machine's load than the rest, when nothing drops.
        'cpu_us_per_imu': 1e6 * (cpu1 - cpu0) / max(
            int(np.count_nonzero((rec[:, 1] >= ns0) & (rec[:, 1] < ns1))) if len(rec) else 0, 1),
    }


def _print(r, label):
    print(f'{label}: {r["rate"]:5d} Hz IMU + {r["rate"] // 10} Hz mag: sent {r["sent"]}, '
          f'dropped {r["dropped"]} ({100.0 * r["dropped"] / max(r["sent"], 1):.2f} %), '
          f'latency p50 {r["p50_ms"]:.3f} ms p99 {r["p99_ms"]:.3f} ms max {r["max_ms"]:.1f} ms, '
          f'node CPU {r["cpu_percent"]:.0f} % of a core ({r["cpu_us_per_imu"]:.0f} us per pose) '
          f'(publisher achieved {r["achieved_rate"]:.0f} Hz)', flush=True)


def floor_node(ns, reliability='reliable'):
    """Run the issue's floor until SIGINT: raw Imu bytes in, a fixed PoseStamped out.

    What the estimator node cannot go below with rclpy and Fast DDS: the same QoS as the node
    (inputs best effort, depth ``SUBSCRIPTION_DEPTH``; ``attitude/pose`` ``reliability``
    (the node's ``output_reliability``), depth ``OUTPUT_DEPTH``), the EventsExecutor spun as
    the node spins it (``node_io.spin``), and per IMU message only the stamp copied into a
    fixed pose's bytes and one publish; magnetometer messages are taken and dropped.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu, MagneticField

    from estimator import node as enode
    from estimator import node_io
    from estimator.cdr import encode_stamped, POSE

    rclpy.init()
    node = rclpy.create_node('floor', namespace=ns)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=enode.SUBSCRIPTION_DEPTH,
                     reliability=ReliabilityPolicy.BEST_EFFORT)
    out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=enode.OUTPUT_DEPTH,
                         reliability=node_io.reliability_policy(reliability))
    pub = node.create_publisher(PoseStamped, 'attitude/pose', out_qos)
    pose = bytearray(encode_stamped([0], 'world', [[0.0] * 6 + [1.0]], POSE)[0])

    def on_imu(data):
        pose[4:12] = data[4:12]  # the header stamp, after the CDR encapsulation header
        pub.publish(bytes(pose))

    node.create_subscription(Imu, 'imu/data_raw', on_imu, qos, raw=True)
    node.create_subscription(MagneticField, 'imu/mag', lambda data: None, qos, raw=True)
    try:
        node_io.spin(node, node_io.make_executor('events'))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _start_node(ns, env, message_path, executor, reliability='reliable'):
    if message_path == 'floor':
        return subprocess.Popen([sys.executable, __file__, '--floor', ns, reliability],
                                env=env, cwd=str(REPO))
    return subprocess.Popen(
        [sys.executable, '-m', 'estimator.node', '--ros-args', '-r', f'__ns:={ns}',
         '-p', f'message_path:={message_path}', '-p', f'executor:={executor}',
         '-p', f'output_reliability:={reliability}'],
        env=env, cwd=str(REPO))


def parse_config(config):
    """Return (message_path, executor, output reliability) of a ``--configs`` entry.

    :param config: ``message_path:executor`` or ``message_path:executor:reliability``
        (``reliable``, the default, or ``best_effort``).
    :raises ValueError: for another form.
    """
    parts = config.split(':')
    if len(parts) == 2:
        parts.append('reliable')
    if len(parts) != 3 or parts[2] not in QOS_RELIABILITIES:
        raise ValueError(f'--configs entries are message_path:executor[:reliable|best_effort], '
                         f'got {config!r}')
    return tuple(parts)


def _stop(proc):
    """Stop ``proc`` as ``stop_node`` does; return its exit code, None when it was killed."""
    rc, killed = stop_process(proc)
    return None if killed else rc


def callback_costs(n=2000):
    """Return ``{message_path or 'core': us of CPU per IMU message}`` of the callbacks.

    Per message: what the executor and the callback do without DDS and the executor's wait:
    for ``objects`` rclpy's deserialisation (the executor's take) and ``_on_imu``, for ``raw``
    ``_on_imu_raw`` of the bytes; both publish their two outputs to a subscriber in this
    process (serialised and written; the sink is never spun). ``raw_unread``: the raw path
    with nobody subscribed to either output (the node then skips them: ``node_io.Listened``).
    ``core``: ``EstimatorCore`` alone on ready messages (the filter's share). A magnetometer
    message goes with every tenth IMU message, as in the live runs.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, MagneticField

    from estimator import bag as bagio
    from estimator.node import node_class

    t0 = 1_800_000_000_000_000_000
    imus, mags = [], []
    for k in range(n):
        t = t0 + k * 1_000_000
        phase = 2.0 * math.pi * 0.2 * k * 1e-3
        imus.append(bagio.serialize(bagio.imu_msg(
            t, 'imu', [0.3 * math.sin(phase), 0.0, 0.2 * math.cos(phase)],
            [0.0, 0.0, 9.80665])))
        mags.append(bagio.serialize(bagio.mag_msg(t, 'imu', [0.0, 2.7e-5, -4.2e-5])))
    from estimator.core import EstimatorCore

    core = EstimatorCore()
    msgs = [deserialize_message(r, Imu) for r in imus]
    mag_msgs = [deserialize_message(r, MagneticField) for r in mags]
    c0 = time.process_time()
    for k in range(n):
        if k % 10 == 0:
            core.on_mag(mag_msgs[k], now_ns=k)
        core.on_imu(msgs[k], now_ns=k)
    out = {'core': 1e6 * (time.process_time() - c0) / n}
    for key in ('objects', 'raw', 'raw_unread'):
        path = key.split('_')[0]
        ns = f'/bench_cost_{os.getpid()}_{key}'
        node = node_class()(namespace=ns, parameter_overrides=[
            Parameter('message_path', value=path)])
        sink = None
        if key != 'raw_unread':
            sink = rclpy.create_node('bench_sink', namespace=ns)
            sink.create_subscription(PoseStamped, 'attitude/pose', lambda data: None, 10,
                                     raw=True)
            sink.create_subscription(Imu, 'imu/data', lambda data: None, 10, raw=True)
            deadline = time.monotonic() + 30.0
            while node._pose_listened.count == 0 or node._imu_listened.count == 0:
                rclpy.spin_once(node, timeout_sec=0.1)  # the matched events
                if time.monotonic() > deadline:
                    raise RuntimeError(f'{key}: the sink did not match the outputs')
        try:
            c0 = time.process_time()
            for k in range(n):
                if path == 'raw':
                    if k % 10 == 0:
                        node._on_mag_raw(mags[k])
                    node._on_imu_raw(imus[k])
                else:
                    if k % 10 == 0:
                        node._on_mag(deserialize_message(mags[k], MagneticField))
                    node._on_imu(deserialize_message(imus[k], Imu))
            out[key] = 1e6 * (time.process_time() - c0) / n
            if node.core.imu_count != n:
                raise RuntimeError(f'{key}: {node.core.imu_count} of {n} IMU messages used')
        finally:
            node.destroy_node()
            if sink is not None:
                sink.destroy_node()
    return out


def executor_costs(n=3000):
    """Return ``{executor: us of CPU per message}`` of taking and dispatching raw messages.

    In-process and without a filter: ``n`` Imu messages (CDR bytes) are published into a deep
    reliable queue first, then the executor delivers them all to a callback that only counts;
    the CPU of that delivery (``time.process_time``, DDS threads included) over ``n``.
    """
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future
    from sensor_msgs.msg import Imu

    from estimator import bag as bagio
    from estimator.node_io import make_executor

    raw = bagio.serialize(bagio.imu_msg(1, 'imu', [0.0, 0.0, 0.0], [0.0, 0.0, 9.8]))
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=n,
                     reliability=ReliabilityPolicy.RELIABLE)
    out = {}
    for name in ('single_threaded', 'events'):
        ctx = rclpy.context.Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        try:
            ns = f'/bench_exec_{os.getpid()}_{name}'
            node = rclpy.create_node('taker', namespace=ns, context=ctx)
            feeder = rclpy.create_node('feeder', namespace=ns, context=ctx)
            got = [0]
            done = Future()

            def on_msg(data, got=got, done=done):
                got[0] += 1
                if got[0] == n:
                    done.set_result(True)
            node.create_subscription(Imu, 'imu', on_msg, qos, raw=True)
            pub = feeder.create_publisher(Imu, 'imu', qos)
            deadline = time.monotonic() + 30.0
            while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                time.sleep(0.02)
            for _ in range(n):
                pub.publish(raw)
            time.sleep(1.0)
            ex = make_executor(name, context=ctx)
            ex.add_node(node)
            c0 = time.process_time()
            ex.spin_until_future_complete(done, timeout_sec=60.0)
            out[name] = 1e6 * (time.process_time() - c0) / max(got[0], 1)
            if got[0] != n:
                raise RuntimeError(f'{name}: {got[0]} of {n} messages delivered')
            ex.remove_node(node)
            node.destroy_node()
            feeder.destroy_node()
        finally:
            ctx.try_shutdown()
    return out


def run_config(config, args, env, tmp):
    """Measure one ``message_path:executor`` configuration; return its results and best rate."""
    message_path, executor, reliability = parse_config(config)
    ns = f'/bench_node_{os.getpid()}_{message_path}_{executor}_{reliability}'
    node = _start_node(ns, env, message_path, executor, reliability)
    listener = PoseListener(ns, reliability)
    results, best = [], None
    try:
        # The node up and its pose publisher matched before anything is measured: its
        # start-up is not in the CPU window and no early pose is lost to discovery.
        deadline = time.monotonic() + 60.0
        while listener.sub.get_publisher_count() == 0:
            if time.monotonic() > deadline or node.poll() is not None:
                raise RuntimeError(f'{config}: the node did not come up')
            time.sleep(0.05)
        time.sleep(1.0)
        r = run_rate(listener, node.pid, ns, args.rate, args.duration, env, tmp)
        _print(r, f'{config} main ({args.duration:.0f} s)')
        results.append(r)
        best = args.rate if r['dropped'] == 0 else None
        for rate in args.ramp:
            r = run_rate(listener, node.pid, ns, rate, args.ramp_duration, env, tmp)
            _print(r, f'{config} ramp ({args.ramp_duration:.0f} s)')
            results.append(r)
            if r['dropped'] or r['achieved_rate'] < 0.98 * rate:
                break
            best = rate
    finally:
        listener.close()
        rc = _stop(node)
    if rc != 0:
        print(f'{config}: the node exited with {rc} on SIGINT', flush=True)
    return results, best


def main(argv=None):
    """Run the benchmark; print one line per configuration and rate, then a summary."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == '--publish':
        ns, rate, duration, out = argv[1:5]
        publish(ns, int(rate), float(duration), out)
        return 0
    if argv and argv[0] == '--floor':
        floor_node(*argv[1:3])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=60.0, help='s at --rate (default 60)')
    ap.add_argument('--rate', type=int, default=1000, help='IMU rate of the main run, Hz')
    ap.add_argument('--ramp', type=int, nargs='*', default=[2000, 3000, 4000, 5000, 6000, 8000],
                    help='IMU rates tried after the main run, until one drops messages')
    ap.add_argument('--ramp-duration', type=float, default=10.0)
    ap.add_argument('--configs', nargs='+', default=['objects:single_threaded', 'raw:events'],
                    help='message_path:executor[:reliable|best_effort] of each node measured '
                    "(default: old and new; the third field is the node's output_reliability, "
                    "default reliable); floor:events is the issue's floor, a node that only "
                    'copies the stamp into a fixed pose')
    ap.add_argument('--domain-id', type=int, default=87)
    ap.add_argument('--costs-only', action='store_true',
                    help='measure only the in-process costs of the callbacks and executors')
    args = ap.parse_args(argv)
    for c in args.configs:
        try:
            parse_config(c)
        except ValueError as e:
            ap.error(str(e))

    env = _ros_env(args.domain_id)
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    import rclpy

    rclpy.init()
    summary = []
    try:
        costs = callback_costs()
        print(f'callbacks in-process (no DDS, no executor wait), CPU per IMU message: '
              f'objects {costs["objects"]:.0f} us, raw {costs["raw"]:.0f} us '
              f'({costs["raw"] / costs["objects"]:.2f} x), of which EstimatorCore alone '
              f'{costs["core"]:.0f} us; raw with neither output subscribed '
              f'{costs["raw_unread"]:.0f} us', flush=True)
        costs = executor_costs()
        print(f'executors in-process (raw messages taken and dispatched to a counting '
              f'callback), CPU per message: single_threaded {costs["single_threaded"]:.0f} us, '
              f'events {costs["events"]:.0f} us '
              f'({costs["events"] / costs["single_threaded"]:.2f} x)', flush=True)
        if args.costs_only:
            return 0
        with tempfile.TemporaryDirectory() as tmp:
            for config in args.configs:
                results, best = run_config(config, args, env, tmp)
                summary.append((config, results[0], best))
    finally:
        rclpy.try_shutdown()
    print(f'load average at the end: {" ".join(f"{x:.2f}" for x in os.getloadavg())} '
          f'({os.cpu_count()} cores)')
    code = 0
    base = summary[0][1]
    for config, r, best in summary:
        ok = r['dropped'] == 0 and r['p99_ms'] <= 1.0 and r['cpu_percent'] <= 20.0
        ok_rate = best is not None and best >= 5000
        print(f'{config}: {args.rate} Hz: dropped {r["dropped"]}, p99 {r["p99_ms"]:.3f} ms, '
              f'CPU {r["cpu_percent"]:.1f} % ({r["cpu_percent"] / base["cpu_percent"]:.2f} x '
              f'{summary[0][0]}); highest rate without drops: {best or "none"} Hz; '
              f'targets (0 drops, p99 <= 1 ms, CPU <= 20 %; >= 5 kHz): '
              f'{"met" if ok else "NOT met"}; {"met" if ok_rate else "NOT met"}')
        code = code if (ok and ok_rate) else 1
    return code


if __name__ == '__main__':
    sys.exit(main())
