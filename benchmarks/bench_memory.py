"""Peak memory of ``estimator replay`` on a 3-minute and a 30-minute bag.

Simulates the AUV scenario (``estimator simulate auv``: 100 Hz IMU, 25 Hz magnetometer,
ground truth at every IMU stamp) for 180 s and 1800 s into a temporary folder, with a BROAD
sidecar beside each bag whose one movement interval covers the whole bag (so the BROAD score
is computed over every sample too). Each bag is then replayed in a fresh subprocess by the
command line, ``estimator replay BAG --output OUT --json`` (plus ``--param`` options, e.g.
``--param use_mag:=false`` for BROAD's 6D score), and the script reports that subprocess's
peak RSS (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss`` of a wrapper process that runs
only that one replay). ``--sorted`` also measures the full-sort path
(``replay_bag(..., stream=False)``: every message loaded first).

A streamed replay keeps one chunk of messages in memory, and its result's rows (estimates,
128 bytes each; ground truth, 40 bytes; diagnostics) in chunks of ``replay.RECORD_ROWS`` rows
in an anonymous temporary file; the scores (and BROAD's, 6D in two passes) are computed over
blocks of ``replay.SCORE_ROWS`` samples read back from it. So its peak should be the same for
both bags (once the short one fills a chunk); the full-sort path holds every message and row.
The script prints, beside the measured difference, what the estimates and the ground truth of
the longer bag's extra IMU messages would take if they were held in memory. Usage::

    .venv/bin/python benchmarks/bench_memory.py [--short 180] [--long 1800] [--sorted]
        [--param NAME:=VALUE ...]
"""

import argparse
import json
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
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc, file=sys.stderr)
"""
SORTED = r"""
import json, sys
sys.path.insert(0, {root!r})
from estimator import replay
from estimator.params import load_settings
fs, ns = load_settings([], {params!r})
r = replay.replay_bag({bag!r}, {out!r}, fs, ns, stream=False)
print(json.dumps({{'estimates': len(r.stamps_ns), 'broad': r.broad}}))
"""


def simulate(path, duration):
    """Write the AUV scenario of ``duration`` s to ``path`` and its whole-bag BROAD sidecar."""
    subprocess.run([sys.executable, '-m', 'estimator.cli', 'simulate', 'auv', '--output',
                    str(path), '--duration', str(duration)], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    interval = {'start_stamp_ns': 0, 'end_stamp_ns': 2**62}
    Path(str(path) + '.broad.json').write_text(json.dumps({'movement_intervals': [interval]}))


def peak_rss(bag, out, stream, params):
    """Return (peak RSS in MiB, estimates, wall s, BROAD mode) of one replay in its process."""
    if stream:
        cmd = [sys.executable, '-m', 'estimator.cli', 'replay', str(bag), '--output', str(out),
               '--json']
        for p in params:
            cmd += ['--param', p]
    else:
        cmd = [sys.executable, '-c', SORTED.format(root=str(ROOT), bag=str(bag), out=str(out),
                                                   params=list(params))]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, '-c', WRAPPER] + cmd, capture_output=True,
                          text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    rss_kib, rc = proc.stderr.split()[-2:]
    if int(rc) != 0:
        raise RuntimeError(f'replay failed: {proc.stderr}')
    summary = json.loads(proc.stdout.splitlines()[-1])
    mode = (summary.get('broad') or {}).get('mode', '-')
    return int(rss_kib) / 1024, int(summary['estimates']), wall, mode


def main(argv=None):
    """Simulate the two bags, replay each in a subprocess and print the peak RSS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--short', type=float, default=180.0, help='short bag, s')
    parser.add_argument('--long', type=float, default=1800.0, help='long bag, s')
    parser.add_argument('--sorted', action='store_true', dest='with_sorted',
                        help='also measure the full-sort replay path')
    parser.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='passed to the replay, e.g. use_mag:=false (BROAD 6D)')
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
                rss, n, wall, mode = peak_rss(bag, out, stream, args.param)
                rows.append((duration, stream, rss, n, wall))
                print(f'  {"streamed" if stream else "sorted":8s} replay of {duration:6.0f} s: '
                      f'peak RSS {rss:7.1f} MiB ({n} estimates, BROAD {mode}, {wall:.1f} s)',
                      flush=True)
    print('\nbag length   path       peak RSS MiB   estimates   process s')
    for duration, stream, rss, n, wall in rows:
        print(f'{duration:8.0f} s   {"streamed" if stream else "sorted":8s} {rss:12.1f} '
              f'{n:11d} {wall:11.1f}')
    for stream in (True, False):
        sel = [r for r in rows if r[1] == stream]
        if len(sel) == 2:
            (_, _, rss_a, n_a, _), (_, _, rss_b, n_b, _) = sel
            held_mib = (n_b - n_a) * (128 + 40) / 2**20
            print(f'{"streamed" if stream else "sorted"}: long - short peak RSS '
                  f'{rss_b - rss_a:+.1f} MiB (long / short {rss_b / rss_a:.2f}) for '
                  f'{n_b - n_a} more IMU messages; their estimates and ground truth held in '
                  f'memory would be {held_mib:.1f} MiB')
    return 0


if __name__ == '__main__':
    sys.exit(main())
