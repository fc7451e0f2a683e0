"""Cost per event of the numpy reference (``estimator.filter.reference``) beside the kernel.

Runs the same recording (the test suite's ``reference_cases.motion``: rest, turns, a spin, an
external acceleration, a magnet; 100 Hz IMU, 50 Hz magnetometer) through both backends'
``run_events`` in one call, at ``M`` = 1 and 16 sets, and prints the time per event (per
set-event for M > 1) and the ratio reference / kernel, measured in the same run. Each figure
is the best of ``--repeat`` runs of the thread's CPU time (``--wall``: the wall clock).
The reference aims at < 1 ms per event at M = 1 (fast enough for the tests).

Usage::

    .venv/bin/python benchmarks/bench_reference.py [--events 2000] [--params-file YAML]
"""

import argparse
from pathlib import Path
import sys
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / 'test'):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from estimator.filter import layout, reference  # noqa: E402
from estimator.params import load_settings  # noqa: E402
from estimator.settings import FilterSettings, NodeSettings  # noqa: E402
from reference_cases import events, motion  # noqa: E402


def _time(backend, settings_list, ns, ev, repeat, clock):
    sw = layout.encode_switches(settings_list, ns)
    ru = layout.encode_rules(ns)
    pa = layout.encode_params(settings_list)
    co = layout.coefficients(pa, sw)
    best = float('inf')
    for _ in range(repeat):
        st = layout.State(len(settings_list))
        backend.reset(sw, ru, pa, co, st.f, st.i)
        t = clock()
        backend.run_events(sw, ru, pa, co, st.f, st.i, *ev, None, None, None, 0)
        best = min(best, clock() - t)
    return best, st


def main(argv=None):
    """Print the reference's and the kernel's cost per event and their ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--events', type=int, default=2000, help='events per run (about)')
    ap.add_argument('--params-file', default=None, help='ROS 2 parameter file (settings)')
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--wall', action='store_true', help='wall clock instead of CPU time')
    args = ap.parse_args(argv)
    if args.params_file:
        fs, ns = load_settings([args.params_file])
    else:
        fs, ns = FilterSettings(), NodeSettings()
    ev = events(motion(n=max(400, int(args.events / 1.5))))
    n = len(ev[0])
    clock = time.perf_counter if args.wall else time.thread_time
    try:
        from estimator.filter import _kernel as kernel
    except ImportError:
        kernel = None
    print(f'{n} events, settings {args.params_file or "defaults"}, '
          f'{"wall" if args.wall else "CPU"} time, best of {args.repeat}')
    for m in (1, 16):
        sets = [fs.replaced(gyro_noise=fs.gyro_noise * (1.0 + 0.01 * k)) for k in range(m)]
        t_ref, st_ref = _time(reference, sets, ns, ev, args.repeat, clock)
        line = f'M={m:3d}: reference {1e6 * t_ref / (n * m):8.1f} us per set-event'
        if kernel is not None:
            t_k, st_k = _time(kernel, sets, ns, ev, args.repeat, clock)
            dq = float(np.max(np.abs(st_ref.q - st_k.q)))
            line += (f', kernel {1e6 * t_k / (n * m):7.3f} us, ratio {t_ref / t_k:7.0f}x '
                     f'(max |dq| {dq:.1e})')
        print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
