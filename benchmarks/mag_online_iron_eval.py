r"""Heading with a hard iron on the body: none, static calibration, online estimate.

The simulator's scenarios (``estimator.simulate``) with a constant hard iron turning with the
body (``static_iron``, a magnet mounted for the whole run), run through the kernel with the
package defaults (or ``--params-file``) three ways in the same run: no calibration, the true
offset as ``mag_hard_iron`` (a perfect ``estimator calibrate-mag``), and the online estimate
(``mag_online_hard_iron_time_constant``). Per scenario and way it prints the heading RMSE over
the whole run and over its second half (deg), the largest heading error in the last 10 s
and, for the online estimate, the learned offset's error (uT and % of the field), the
directions observed and the realignments. With ``--hull`` also the turntable's hull
disturbances (``simulate.hull_disturbance``, no hard iron) with the estimate off and on.

Usage::

    .venv/bin/python benchmarks/mag_online_iron_eval.py --hard-iron 30 -20 15 --hull
"""

import argparse
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from estimator import metrics, params, simulate as sim  # noqa: E402
from estimator.filter import layout  # noqa: E402
from estimator.filter.kernel import KernelFilter  # noqa: E402

SCENARIOS = ('turntable', 'auv', 'seed')


def heading_scores(sc, record):
    """Return (RMSE whole run, RMSE second half, max in the last 10 s), deg."""
    q = record[:, layout.RECORD.slice('q')]
    err = np.degrees(np.abs(metrics.angle_errors(q, sc.q_true).heading))
    t = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9
    half, last = t >= 0.5 * t[-1], t >= t[-1] - 10.0
    return (float(np.sqrt(np.mean(err ** 2))), float(np.sqrt(np.mean(err[half] ** 2))),
            float(np.max(err[last])))


def main(argv=None):
    """Run the three ways on each scenario; print the table; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--hard-iron', type=float, nargs=3, default=(30.0, -20.0, 15.0),
                    metavar=('X', 'Y', 'Z'), help='offset, uT, body axes (default 30 -20 15)')
    ap.add_argument('--time-constant', type=float, default=30.0,
                    help='mag_online_hard_iron_time_constant of the online way, s')
    ap.add_argument('--params-file', action='append', default=[])
    ap.add_argument('-p', dest='overrides', action='append', default=[])
    ap.add_argument('--scenarios', nargs='*', default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--hull', action='store_true',
                    help="also the turntable's hull disturbances, estimate off and on")
    args = ap.parse_args(argv)
    h = np.array(args.hard_iron) * 1e-6
    print('| scenario | none | static calibration | online | online offset error |')
    print('|---|---|---|---|---|')
    for name in args.scenarios:
        sc = sim.static_iron(sim.SCENARIOS[name](seed=args.seed), h)
        fs, ns = params.load_settings(args.params_file,
                                      [f'world_frame:={sc.world_frame}'] + args.overrides)
        online = fs.replaced(mag_online_hard_iron_time_constant=args.time_constant)
        ev = sim.scenario_events(sc)
        plain = KernelFilter([fs, online], ns)
        out = plain.run(ev, record='imu')
        static = KernelFilter([fs], ns.replaced(mag_hard_iron=tuple(h)))
        out_static = static.run(ev, record='imu')
        cells = [heading_scores(sc, out.record[:, 0]), heading_scores(sc, out_static.record[:, 0]),
                 heading_scores(sc, out.record[:, 1])]
        st = plain.state
        field = float(np.linalg.norm(sc.m))
        off = float(np.linalg.norm(st.mag_iron_offset[1] - h))
        print(f'| {name} | ' + ' | '.join('%.2f / %.2f / %.2f' % c for c in cells)
              + f' | {off * 1e6:.2f} uT ({100 * off / field:.1f} %), '
              f'{int(st.mag_iron_observed[1])} directions, '
              f'{int(st.mag_iron_realignments[1])} realignments |')
    print('(heading RMSE over the run / over its second half / largest in the last 10 s, deg)')
    if args.hull:
        hull_table(args)
    return 0


def hull_table(args):
    """Print the turntable's hull disturbances (no hard iron) with the estimate off and on."""
    print()
    print('| turntable, 60 s | off | on | offset learned, uT |')
    print('|---|---|---|---|')
    base = sim.turntable_scenario(seed=3, duration=60.0)
    for kind in sim.HULL_DISTURBANCES:
        sc = sim.hull_disturbance(base, kind)
        fs, ns = params.load_settings(args.params_file,
                                      [f'world_frame:={sc.world_frame}'] + args.overrides)
        kf = KernelFilter([fs, fs.replaced(
            mag_online_hard_iron_time_constant=args.time_constant)], ns)
        out = kf.run(sim.scenario_events(sc), record='imu')
        t = (sc.stamps_ns - sc.stamps_ns[0]) * 1e-9
        cells = []
        for k in range(2):
            q = out.record[:, k, layout.RECORD.slice('q')]
            err = np.degrees(np.abs(metrics.angle_errors(q, sc.q_true).heading))
            cells.append('%.2f / %.2f' % (np.sqrt(np.mean(err[t >= 10.0] ** 2)),
                                          np.max(err[t >= t[-1] - 10.0])))
        b = kf.state.mag_iron_offset[1] * 1e6
        print(f'| {kind} | ' + ' | '.join(cells) + ' | ' + ' '.join(f'{v:.1f}' for v in b) + ' |')
    print('(heading RMSE after 10 s / largest in the last 10 s, deg)')


if __name__ == '__main__':
    sys.exit(main())
