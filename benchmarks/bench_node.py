"""The live node over loopback: drops, latency publish -> ``attitude/pose``, CPU, highest rate.

Starts ``python -m estimator.node`` (loopback DDS: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``,
a domain id and a namespace of its own) and, for each rate, a publisher process that sends
synthetic ``sensor_msgs/Imu`` at the IMU rate and ``sensor_msgs/MagneticField`` at a tenth of
it (1 kHz + 100 Hz first), each stamped with its publish time (``time.time_ns()``). This process
subscribes to the node's ``attitude/pose`` (stamp = the IMU stamp) and measures:

- **dropped**: IMU messages published in the measured window without a pose back;
- **latency**: receipt time minus stamp, p50 / p99 / max, in ms (same machine, same clock);
- **CPU**: the node process's user + system time over the window (``/proc/<pid>/stat``), in %
  of one core;
- after the main run, a ramp (``--ramp`` rates, ``--ramp-duration`` s each) to the highest
  rate with no drop.

Usage::

    .venv/bin/python benchmarks/bench_node.py [--duration 60] [--ramp 2000 3000 4000]

Target (performance issue): no drops at 1 kHz, p99 under 2 ms.
"""

import argparse
import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

WARMUP_S = 1.0  # published before the measured window (node start-up, discovery)
TAIL_S = 1.0  # waited after the last message for the last poses


def _ros_env(domain_id):
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONPATH'] = f'{REPO}{os.pathsep}{env.get("PYTHONPATH", "")}'
    return env


def start_node(domain_id, name):
    """Start ``python -m estimator.node`` (defaults) in a namespace of its own, with rclpy.

    Sets this process's DDS environment (loopback, ``domain_id``) and calls ``rclpy.init()``.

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

    node.send_signal(signal.SIGINT)
    try:
        rc = node.wait(timeout=10)
    except subprocess.TimeoutExpired:
        node.kill()
        rc = node.wait()
    rclpy.try_shutdown()
    return rc


def _cpu_seconds(pid):
    """Return user + system CPU time of process ``pid`` in s (``/proc/<pid>/stat``)."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


# --- publisher process -----------------------------------------------------------------------

def publish(ns, rate, duration, out_path, mag_every=10):
    """Publish IMU at ``rate`` Hz (and mag every ``mag_every``-th) for warm-up + ``duration``.

    Writes ``{'stamps': [...], 'window': [t0, t1], 'late': n}`` as JSON to ``out_path``: the
    stamps (ns) of the IMU messages in the measured window.
    """
    import rclpy
    from sensor_msgs.msg import Imu, MagneticField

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
    imu, mag = Imu(), MagneticField()
    imu.header.frame_id = mag.header.frame_id = 'imu'
    imu.linear_acceleration.z = 9.80665
    mag.magnetic_field.y, mag.magnetic_field.z = 2.7e-5, -4.2e-5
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
        phase = 2.0 * math.pi * 0.2 * k * period
        imu.angular_velocity.x = 0.3 * math.sin(phase)
        imu.angular_velocity.z = 0.2 * math.cos(phase)
        if k % mag_every == 0:
            mag.header.stamp.sec, mag.header.stamp.nanosec = sec, nsec
            mag_pub.publish(mag)
        imu.header.stamp.sec, imu.header.stamp.nanosec = sec, nsec
        imu_pub.publish(imu)
        if k >= n_warm:
            stamps.append(t)
    Path(out_path).write_text(json.dumps({'stamps': stamps, 'late': late,
                                          'elapsed': time.monotonic() - t_start}))
    node.destroy_node()
    rclpy.try_shutdown()


# --- measuring process -----------------------------------------------------------------------

class PoseListener:
    """Subscribe to ``<ns>/attitude/pose``; record (stamp ns, receipt ns) of every pose."""

    def __init__(self, ns):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.node = rclpy.create_node('bench_listener', namespace=ns)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.records = []
        self.node.create_subscription(PoseStamped, 'attitude/pose', self._on_pose, qos)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on_pose(self, msg):
        now = time.time_ns()
        s = msg.header.stamp
        self.records.append((s.sec * 1_000_000_000 + s.nanosec, now))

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
        self.node.destroy_node()


def run_rate(listener, node_pid, ns, rate, duration, env, tmp):
    """Publish at ``rate`` for ``duration`` s; return the figures of the measured window."""
    out = Path(tmp) / f'pub_{rate}.json'
    cmd = [sys.executable, __file__, '--publish', ns, str(rate), str(duration), str(out)]
    listener.take()
    pub = subprocess.Popen(cmd, env=env)
    # CPU of the node over the measured window (the publisher's warm-up excluded).
    time.sleep(0.5 + WARMUP_S)
    cpu0, wall0 = _cpu_seconds(node_pid), time.monotonic()
    rc = pub.wait()
    cpu1, wall1 = _cpu_seconds(node_pid), time.monotonic()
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
    }


def _print(r, label):
    print(f'{label}: {r["rate"]:5d} Hz IMU + {r["rate"] // 10} Hz mag: sent {r["sent"]}, '
          f'dropped {r["dropped"]} ({100.0 * r["dropped"] / max(r["sent"], 1):.2f} %), '
          f'latency p50 {r["p50_ms"]:.3f} ms p99 {r["p99_ms"]:.3f} ms max {r["max_ms"]:.1f} ms, '
          f'node CPU {r["cpu_percent"]:.0f} % of a core '
          f'(publisher achieved {r["achieved_rate"]:.0f} Hz)', flush=True)


def main(argv=None):
    """Run the benchmark; print one line per rate."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == '--publish':
        ns, rate, duration, out = argv[1:5]
        publish(ns, int(rate), float(duration), out)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=60.0, help='s at --rate (default 60)')
    ap.add_argument('--rate', type=int, default=1000, help='IMU rate of the main run, Hz')
    ap.add_argument('--ramp', type=int, nargs='*', default=[1500, 2000, 3000, 4000, 6000],
                    help='IMU rates tried after the main run, until one drops messages')
    ap.add_argument('--ramp-duration', type=float, default=10.0)
    ap.add_argument('--domain-id', type=int, default=87)
    args = ap.parse_args(argv)

    node, ns, env = start_node(args.domain_id, 'bench_node')
    listener = PoseListener(ns)
    results = []
    code = 0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            r = run_rate(listener, node.pid, ns, args.rate, args.duration, env, tmp)
            _print(r, f'main ({args.duration:.0f} s)')
            results.append(r)
            best = args.rate if r['dropped'] == 0 else None
            for rate in args.ramp:
                r = run_rate(listener, node.pid, ns, rate, args.ramp_duration, env, tmp)
                _print(r, f'ramp ({args.ramp_duration:.0f} s)')
                results.append(r)
                if r['dropped'] or r['achieved_rate'] < 0.98 * rate:
                    break
                best = rate
        main_r = results[0]
        print(f'highest rate without drops: {best} Hz' if best else 'drops at every rate')
        ok = main_r['dropped'] == 0 and main_r['p99_ms'] < 2.0
        print(f'target (no drops at {args.rate} Hz, p99 < 2 ms): {"met" if ok else "NOT met"}')
        code = 0 if ok else 1
    finally:
        listener.close()
        stop_node(node)
    return code


if __name__ == '__main__':
    sys.exit(main())
