"""Soak: the live node for a long run at 1 kHz IMU + 100 Hz magnetometer.

Starts ``python -m estimator.node`` with its defaults (loopback DDS: a domain id and a
namespace of its own) and a publisher process (``bench_node.py --publish``: synthetic
``sensor_msgs/Imu`` at ``--rate`` and ``sensor_msgs/MagneticField`` at a tenth of it, stamped
with the publish time) for ``--duration`` s, and reports over the whole window:

- **drops**: IMU messages published without a pose back on ``attitude/pose``;
- **latency** receipt - stamp (same machine, same clock): p50, p90, p99, p99.9, max, and p99
  per tenth of the run (a drift shows there);
- **RSS** of the node process (``/proc/<pid>/status`` ``VmRSS``) at the start of the window,
  after the first ``--sample-period`` (start-up allocations done), its end, and its maximum,
  sampled every ``--sample-period`` s;
- **CPU** of the node (user + system) in % of one core;
- **every counter** of the node's last ``/diagnostics`` report while the traffic ran
  (``rejected_*``, ``resets``, message counts, rates, the state), the number of reports per
  level and their messages.

Usage::

    .venv/bin/python benchmarks/bench_soak.py [--duration 600] [--rate 1000] [--json]

Exit code 0 when nothing was dropped and the RSS grew by less than ``--rss-tolerance`` MiB
(default 5) after the first sample period (the start-up's allocations), else 1.
"""

import argparse
import json
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_node import (  # noqa: E402
    _cpu_seconds, PoseListener, start_node, stop_node, WARMUP_S)

TAIL_S = 2.0  # waited after the last message for the last poses and a diagnostics report


def rss_mib(pid):
    """Return the resident set size of process ``pid`` in MiB (``/proc/<pid>/status``)."""
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f'no VmRSS for process {pid}')


class DiagnosticsListener:
    """Keep the ``/diagnostics`` statuses of one node (by its ``hardware_id``).

    A node and an executor thread of its own, so that ``PoseListener`` (``bench_node``'s)
    stays as it is measured there.
    """

    def __init__(self, ns, hardware_id):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        self.hardware_id = hardware_id
        self.reports = []  # (monotonic receipt time, level, message, [(key, value)])
        self._lock = threading.Lock()
        self.node = rclpy.create_node('bench_soak_diagnostics', namespace=ns)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.1)

    def close(self):
        """Stop the executor thread and destroy the node."""
        self._stop = True
        self.thread.join(timeout=2.0)
        self.node.destroy_node()

    def _on_diag(self, msg):
        now = time.monotonic()
        for s in msg.status:
            if s.hardware_id == self.hardware_id:
                level = int.from_bytes(s.level, 'little') if isinstance(s.level, bytes) \
                    else int(s.level)
                with self._lock:
                    self.reports.append((now, level, s.message,
                                         [(kv.key, kv.value) for kv in s.values]))

    def summary(self, t0, t1):
        """Return the last report received in ``[t0, t1]`` and the count per level there."""
        with self._lock:
            inside = [r for r in self.reports if t0 <= r[0] <= t1]
        levels = {}
        for r in inside:
            levels[r[1]] = levels.get(r[1], 0) + 1
        level, message, values = inside[-1][1:] if inside else (None, '', [])
        # The kinds of messages, numbers replaced by N, with how many reports had each.
        kinds = {}
        for r in inside:
            for part in r[2].split('; '):
                kind = re.sub(r'-?[0-9][0-9.e+-]*', 'N', part)
                kinds[kind] = kinds.get(kind, 0) + 1
        return {'level': level, 'message': message, 'values': dict(values),
                'reports_by_level': levels, 'message_kinds': kinds}


def _percentiles(lat_ms):
    if not len(lat_ms):
        return {k: float('nan') for k in ('p50', 'p90', 'p99', 'p99_9', 'max')}
    p = np.percentile(lat_ms, [50, 90, 99, 99.9])
    return {'p50': float(p[0]), 'p90': float(p[1]), 'p99': float(p[2]), 'p99_9': float(p[3]),
            'max': float(np.max(lat_ms))}


def soak(args):
    """Run the soak; return the figures as a dict."""
    node, ns, env = start_node(args.domain_id, 'bench_soak')
    listener = PoseListener(ns)
    diag = DiagnosticsListener(ns, f'{ns}/attitude_estimator')
    chunks, samples = [], []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / 'pub.json'
            pub = subprocess.Popen([sys.executable, str(HERE / 'bench_node.py'), '--publish',
                                    ns, str(args.rate), str(args.duration), str(out)], env=env)
            # The window starts after the publisher's discovery wait and its warm-up.
            deadline = time.monotonic() + 60.0
            while not listener.records and pub.poll() is None:
                if time.monotonic() > deadline:
                    raise RuntimeError('no pose from the node within 60 s')
                time.sleep(0.05)
            time.sleep(WARMUP_S)
            listener.take()
            t0 = time.monotonic()
            cpu0 = _cpu_seconds(node.pid)
            rss0 = rss_mib(node.pid)
            samples.append((0.0, rss0))
            while pub.poll() is None:
                time.sleep(min(args.sample_period, 1.0))
                now = time.monotonic() - t0
                if now - samples[-1][0] >= args.sample_period:
                    samples.append((now, rss_mib(node.pid)))
                    chunks.append(listener.take())
                    if args.progress:
                        print(f'  {now:6.0f} s: RSS {samples[-1][1]:.1f} MiB, '
                              f'{sum(len(c) for c in chunks)} poses', flush=True)
            cpu1, wall = _cpu_seconds(node.pid), time.monotonic() - t0
            t_end = time.monotonic()
            samples.append((wall, rss_mib(node.pid)))
            if pub.returncode != 0:
                raise RuntimeError(f'publisher exited with {pub.returncode}')
            time.sleep(TAIL_S)
            chunks.append(listener.take())
            sent = json.loads(out.read_text())
    finally:
        listener.close()
        diag.close()
        node_rc = stop_node(node)
    stamps = np.array(sent['stamps'], dtype=np.int64)
    rec = np.concatenate([c for c in chunks if len(c)] or [np.zeros((0, 2), np.int64)])
    got = np.isin(stamps, rec[:, 0])
    inside = rec[np.isin(rec[:, 0], stamps)]
    lat_ms = (inside[:, 1] - inside[:, 0]) * 1e-6
    order = np.argsort(inside[:, 0], kind='stable')
    tenths = [float(np.percentile(part, 99)) if len(part) else float('nan')
              for part in np.array_split(lat_ms[order], 10)]
    rss = np.array([r for _, r in samples])
    settled = rss[1] if len(rss) > 2 else rss[0]  # after the first sample period
    return {
        'duration_s': args.duration, 'rate_hz': args.rate, 'mag_rate_hz': args.rate / 10,
        'sent': int(len(stamps)), 'received': int(got.sum()), 'dropped': int((~got).sum()),
        'publisher_late': sent['late'],
        'achieved_rate_hz': len(stamps) / max(sent['elapsed'] - WARMUP_S, 1e-9),
        'latency_ms': _percentiles(lat_ms), 'p99_per_tenth_ms': tenths,
        'rss_mib': {'start': float(rss[0]), 'settled': float(settled), 'end': float(rss[-1]),
                    'max': float(rss.max()), 'growth': float(rss[-1] - rss[0]),
                    'growth_after_first_sample': float(rss[-1] - settled)},
        'rss_samples': [(round(t, 1), round(r, 2)) for t, r in samples],
        'cpu_percent': 100.0 * (cpu1 - cpu0) / wall,
        # The node's diagnostics while the traffic ran (its last report and the levels).
        'diagnostics': diag.summary(t0, t_end),
        'node_exit_code': node_rc,
        'load_average': os.getloadavg(),
    }


def report(r):
    """Return the human-readable lines of a soak's figures."""
    lat = r['latency_ms']
    rss = r['rss_mib']
    d = r['diagnostics']
    lines = [
        f'soak: {r["duration_s"]:.0f} s at {r["rate_hz"]} Hz IMU + {r["mag_rate_hz"]:.0f} Hz mag '
        f'(publisher achieved {r["achieved_rate_hz"]:.0f} Hz, {r["publisher_late"]} late)',
        f'dropped {r["dropped"]} of {r["sent"]} '
        f'({100.0 * r["dropped"] / max(r["sent"], 1):.3f} %)',
        f'latency p50 {lat["p50"]:.3f} ms, p90 {lat["p90"]:.3f} ms, p99 {lat["p99"]:.3f} ms, '
        f'p99.9 {lat["p99_9"]:.3f} ms, max {lat["max"]:.1f} ms',
        'p99 per tenth of the run, ms: ' + ' '.join(f'{x:.2f}' for x in r['p99_per_tenth_ms']),
        f'node RSS start {rss["start"]:.1f} MiB, after the first sample period '
        f'{rss["settled"]:.1f} MiB, end {rss["end"]:.1f} MiB, max {rss["max"]:.1f} MiB '
        f'(growth {rss["growth"]:+.2f} MiB; {rss["growth_after_first_sample"]:+.2f} MiB after '
        'the first sample period)',
        f'node CPU {r["cpu_percent"]:.0f} % of a core; load average '
        + ' '.join(f'{x:.2f}' for x in r['load_average']),
        'diagnostics during the run: reports by level '
        + ', '.join(f'{k}: {v}' for k, v in sorted(d['reports_by_level'].items()))
        + '; their message parts (numbers as N): '
        + ' | '.join(f'{k} ({v})' for k, v in sorted(d['message_kinds'].items())),
        f'last report during the run: level {d["level"]} ({d["message"]}), its values:',
    ]
    lines += [f'  {k} = {v}' for k, v in d['values'].items()]
    lines.append(f'node exit code {r["node_exit_code"]}')
    return lines


def main(argv=None):
    """Run the soak; print the figures (and ``--json``: one JSON object last)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=600.0, help='s of traffic (default 600)')
    ap.add_argument('--rate', type=int, default=1000, help='IMU rate, Hz (mag: a tenth)')
    ap.add_argument('--sample-period', type=float, default=10.0, help='s between RSS samples')
    ap.add_argument('--rss-tolerance', type=float, default=5.0,
                    help='MiB of RSS growth still called flat (default 5)')
    ap.add_argument('--domain-id', type=int, default=87)
    ap.add_argument('--progress', action='store_true', help='print every RSS sample')
    ap.add_argument('--json', action='store_true', help='print the figures as JSON too')
    args = ap.parse_args(argv)
    if not args.duration > 0 or not args.sample_period > 0:
        ap.error('--duration and --sample-period must be > 0')
    r = soak(args)
    for line in report(r):
        print(line)
    if args.json:
        print(json.dumps(r))
    ok = r['dropped'] == 0 and r['rss_mib']['growth_after_first_sample'] < args.rss_tolerance
    print(f'no drops and flat RSS (growth < {args.rss_tolerance:g} MiB after the first sample '
          'period): '
          f'{"yes" if ok else "NO"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
