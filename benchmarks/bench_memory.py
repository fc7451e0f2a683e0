"""Peak memory of ``estimator replay`` on a 3-minute and a 30-minute bag.

Simulates the AUV scenario (``estimator simulate auv``: 100 Hz IMU, 25 Hz magnetometer,
ground truth at every IMU stamp) for 180 s and 1800 s into a temporary folder, then replays
each bag with ``--output`` in a fresh subprocess and reports that subprocess's peak RSS
(``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss`` of a wrapper process that runs only that
one replay). ``--sorted`` also measures the full-sort path (every message loaded first).

What still grows with bag length in a streamed replay is the result itself: the per-estimate
arrays of ``ReplayResult`` (q, sigma, trace, biases, NIS: 128 bytes per IMU message), the
ground truth (40 bytes per pose) and the scores computed from them; the script prints that
estimate beside the measured difference. Usage::

    .venv/bin/python benchmarks/bench_memory.py [--short 180] [--long 1800] [--sorted]
"""

import argparse
from pathlib import Path
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parents[1]

# Run in a wrapper so that RUSAGE_CHILDREN sees this one replay only.
WRAPPER = r"""
import resource, subprocess, sys
rc = subprocess.call(sys.argv[1:])
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc)
"""
REPLAY = r"""
import sys, time
sys.path.insert(0, {root!r})
from estimator import replay
t0 = time.perf_counter()
r = replay.replay_bag({bag!r}, {out!r}, stream={stream!r})
print(len(r.stamps_ns), time.perf_counter() - t0, file=sys.stderr)
"""


def simulate(path, duration):
    """Write the AUV scenario of ``duration`` s to ``path`` (in a subprocess)."""
    subprocess.run([sys.executable, '-m', 'estimator.cli', 'simulate', 'auv', '--output',
                    str(path), '--duration', str(duration)], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)


def peak_rss(bag, out, stream):
    """Return (peak RSS in MiB, estimates, wall s) of one replay in a fresh process."""
    code = REPLAY.format(root=str(ROOT), bag=str(bag), out=str(out), stream=stream)
    proc = subprocess.run([sys.executable, '-c', WRAPPER, sys.executable, '-c', code],
                          capture_output=True, text=True, cwd=ROOT)
    rss_kib, rc = proc.stdout.split()
    if int(rc) != 0:
        raise RuntimeError(f'replay failed: {proc.stderr}')
    n, wall = proc.stderr.split()[-2:]
    return int(rss_kib) / 1024, int(n), float(wall)


def main(argv=None):
    """Simulate the two bags, replay each in a subprocess and print the peak RSS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--short', type=float, default=180.0, help='short bag, s')
    parser.add_argument('--long', type=float, default=1800.0, help='long bag, s')
    parser.add_argument('--sorted', action='store_true', dest='with_sorted',
                        help='also measure the full-sort replay path')
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix='bench_memory_') as tmp:
        tmp = Path(tmp)
        rows = []
        for duration in (args.short, args.long):
            bag = tmp / f'auv_{int(duration)}s'
            t0 = time.perf_counter()
            simulate(bag, duration)
            print(f'simulated {bag.name} in {time.perf_counter() - t0:.1f} s', flush=True)
            for stream in ((True, False) if args.with_sorted else (True,)):
                out = tmp / f'out_{int(duration)}_{stream}'
                rss, n, wall = peak_rss(bag, out, stream)
                rows.append((duration, stream, rss, n, wall))
                print(f'  {"streamed" if stream else "sorted":8s} replay of {duration:6.0f} s: '
                      f'peak RSS {rss:7.1f} MiB ({n} estimates, {wall:.1f} s)', flush=True)
    print('\nbag length   path       peak RSS MiB   estimates   replay s')
    for duration, stream, rss, n, wall in rows:
        print(f'{duration:8.0f} s   {"streamed" if stream else "sorted":8s} {rss:12.1f} '
              f'{n:11d} {wall:10.1f}')
    for stream in (True, False):
        sel = [r for r in rows if r[1] == stream]
        if len(sel) == 2:
            (_, _, rss_a, n_a, _), (_, _, rss_b, n_b, _) = sel
            result_mib = (n_b - n_a) * (128 + 40) / 2**20
            print(f'{"streamed" if stream else "sorted"}: long / short peak RSS '
                  f'{rss_b / rss_a:.2f} (+{rss_b - rss_a:.1f} MiB for {n_b - n_a} more IMU '
                  f'messages; result arrays and ground truth alone: {result_mib:.1f} MiB)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
