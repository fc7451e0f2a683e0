"""What ``make run`` runs: the node on a bag, live, with a status line and the final RMSE.

1. starts the installed node ``attitude_estimator`` as a subprocess (real rclpy, DDS on
   loopback) with ``--ros-args --params-file FILE [-p name:=value ...]``;
2. plays the bag's ``/imu/data_raw`` and ``/imu/mag`` into it at the recorded rate times
   ``--speed`` (:mod:`estimator.player`);
3. subscribes to ``attitude/pose`` and ``/diagnostics`` and prints a status line (roll, pitch,
   yaw, attitude sigma, covariance trace, diagnostics level), updated in place on a terminal
   and every few seconds otherwise;
4. at the end prints the RMSE of the estimates against the bag's ``/ground_truth/pose``
   matched by stamp (sign-invariant total angle, inclination and heading, deg) and the
   number of estimates against IMU messages sent;
5. stops the node with SIGINT and checks that it exits with code 0.

The world frame comes from the params file; ``--world-frame auto`` (default) passes the bag's
own ``world_frame`` (metadata custom_data) as ``-p world_frame:=...`` when the bag names one.

Usage: ``python -m estimator.demo --bag bags/auv_waves --params-file config/estimator.yaml
--speed 1.0``. Exit code 0 when the node produced estimates and stopped cleanly.
"""

import argparse
import math
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from estimator.bag import bag_world_frame
from estimator.interrupt import stop_process

NODE_EXECUTABLE = 'attitude_estimator'
GROUND_TRUTH_TOPIC = '/ground_truth/pose'
WORLD_FRAMES = ('enu', 'ned', 'nwu')
WARMUP_S = 10.0


def node_command():
    """Return the command that starts the node: the installed console script.

    Looks beside the running interpreter first (the venv's ``bin``), then on ``PATH``;
    falls back to ``python -m estimator.node``.
    """
    beside = Path(sys.executable).parent / NODE_EXECUTABLE
    if beside.exists():
        return [str(beside)]
    found = shutil.which(NODE_EXECUTABLE)
    if found:
        return [found]
    return [sys.executable, '-m', 'estimator.node']


def rpy_deg(q):
    """Return roll, pitch, yaw in degrees (REP 103 fixed x, y, z axes) of ``q`` = x, y, z, w."""
    x, y, z, w = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def match_by_stamp(est_stamps, est_q, ref_stamps, ref_q):
    """Return the estimates and references that share a stamp.

    :param est_stamps: (N,) int ns; ``est_q`` (N, 4) x, y, z, w.
    :param ref_stamps: (M,) int ns; ``ref_q`` (M, 4).
    :returns: ``(stamps (K,), est (K, 4), ref (K, 4))`` in stamp order.
    """
    ref = {int(t): i for i, t in enumerate(ref_stamps)}
    idx = [(i, ref[int(t)]) for i, t in enumerate(est_stamps) if int(t) in ref]
    if not idx:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4)), np.zeros((0, 4))
    idx.sort(key=lambda p: est_stamps[p[0]])
    ie = np.array([p[0] for p in idx])
    ir = np.array([p[1] for p in idx])
    return (np.asarray(est_stamps, dtype=np.int64)[ie], np.asarray(est_q)[ie],
            np.asarray(ref_q)[ir])


def rmse_report(est_stamps, est_q, ref_stamps, ref_q, warmup_s=WARMUP_S):
    """Return the lines of the RMSE report (deg) of estimates against ground truth by stamp.

    :param est_stamps: (N,) int ns; ``est_q`` (N, 4) x, y, z, w.
    :param ref_stamps: (M,) int ns; ``ref_q`` (M, 4).
    :param warmup_s: a second row leaves out the first ``warmup_s`` s of estimates.
    """
    from estimator.metrics import angle_errors

    stamps, e, r = match_by_stamp(est_stamps, est_q, ref_stamps, ref_q)
    if len(stamps) == 0:
        return ['RMSE: no estimate shares a stamp with the ground truth']
    lines = [f'RMSE against {GROUND_TRUTH_TOPIC} ({len(stamps)} stamps matched, '
             'sign-invariant, deg):']
    rows = [('all', np.ones(len(stamps), dtype=bool)),
            (f'after {warmup_s:g} s', stamps >= stamps[0] + int(warmup_s * 1e9))]
    lines.append(f'  {"samples":<14}{"n":>7}{"total":>10}{"inclination":>13}{"heading":>10}'
                 f'{"max total":>11}')
    for name, sel in rows:
        if not sel.any():
            continue
        err = angle_errors(e[sel], r[sel])
        tot, inc, hdg = (np.degrees(np.sqrt(np.mean(np.square(a))))
                         for a in (err.total, err.inclination, err.heading))
        lines.append(f'  {name:<14}{int(sel.sum()):>7}{tot:>10.3f}{inc:>13.3f}{hdg:>10.3f}'
                     f'{np.degrees(err.total.max()):>11.3f}')
    return lines


class _Status:
    """The live status line: latest estimate and diagnostics."""

    LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}

    def __init__(self, duration_s, tty):
        self.duration_s = duration_s
        self.tty = tty
        self.q = None
        self.diag = {}
        self.level = None
        self.message = ''
        self.last_print = 0.0
        self.width = 0

    def line(self, t_s, n_est, n_imu):
        parts = [f't {t_s:6.1f}/{self.duration_s:.1f} s']
        if self.q is not None:
            r, p, y = rpy_deg(self.q)
            parts.append(f'roll {r:+7.2f} pitch {p:+7.2f} yaw {y:+8.2f} deg')
        else:
            parts.append('no estimate yet')
        sig = [self.diag.get(f'attitude_sigma_{a}_deg') for a in 'xyz']
        if all(s is not None for s in sig):
            parts.append('sigma ' + '/'.join(f'{float(s):.2f}' for s in sig) + ' deg')
        if 'covariance_trace' in self.diag:
            parts.append(f'trace {float(self.diag["covariance_trace"]):.2e}')
        if self.level is not None:
            parts.append(f'diag {self.LEVELS.get(self.level, self.level)}')
        parts.append(f'est {n_est}/{n_imu}')
        return '  '.join(parts)

    def show(self, t_s, n_est, n_imu, force=False):
        now = time.monotonic()
        period = 0.2 if self.tty else 5.0
        if not force and now - self.last_print < period:
            return
        self.last_print = now
        text = self.line(t_s, n_est, n_imu)
        if self.tty:
            pad = max(0, self.width - len(text))
            self.width = len(text)
            sys.stdout.write('\r' + text + ' ' * pad)
        else:
            sys.stdout.write(text + '\n')
        sys.stdout.flush()

    def end(self):
        if self.tty:
            sys.stdout.write('\n')
            sys.stdout.flush()


def _tail(path, n=30):
    try:
        return '\n'.join(Path(path).read_text(errors='replace').splitlines()[-n:])
    except OSError:
        return ''


def build_parser():
    """Return the demo's argument parser."""
    p = argparse.ArgumentParser(prog='python -m estimator.demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--bag', required=True, help='bag folder with /imu/data_raw (+ /imu/mag, '
                   f'{GROUND_TRUTH_TOPIC})')
    p.add_argument('--params-file', action='append', default=[],
                   help='ROS parameter file for the node (repeatable)')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                   help='parameter override passed to the node (repeatable)')
    p.add_argument('--speed', type=float, default=1.0,
                   help='playback rate factor; <= 0: as fast as possible, in lock step with '
                   'the node (default 1.0)')
    p.add_argument('--duration', type=float, default=None,
                   help='play only the first DURATION s of the bag')
    p.add_argument('--world-frame', default='auto', choices=('auto', 'params') + WORLD_FRAMES,
                   help="auto: the bag metadata's world_frame when it has one; params: the "
                   "params file's; or force one (default auto)")
    p.add_argument('--startup-timeout', type=float, default=20.0,
                   help='seconds to wait for the node to come up (default 20)')
    return p


def run(args):
    """Run the demo with parsed ``args``; return the exit code."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', '57')

    from estimator.bag import bag_info, read_topic_arrays
    from estimator.player import BagPlayer, IMU_TOPIC, load_messages, MAG_TOPIC

    print(f'demo: reading {args.bag} ...', flush=True)
    info = bag_info(args.bag)
    topics = [t for t in (IMU_TOPIC, MAG_TOPIC) if t in info['topics']]
    if IMU_TOPIC not in topics:
        print(f'demo: {args.bag} has no {IMU_TOPIC}', file=sys.stderr)
        return 2
    messages = load_messages(args.bag, topics, duration_s=args.duration)
    n_imu = sum(1 for m in messages if m[0] == IMU_TOPIC)
    duration_s = (messages[-1][1] - messages[0][1]) * 1e-9 if messages else 0.0
    truth = None
    if GROUND_TRUTH_TOPIC in info['topics']:
        truth = read_topic_arrays(args.bag, [GROUND_TRUTH_TOPIC])[GROUND_TRUTH_TOPIC]
    counts = ', '.join(f'{t} {sum(1 for m in messages if m[0] == t)}' for t in topics)
    print(f'demo: {duration_s:.1f} s of bag: {counts}; ground truth: '
          f'{"yes" if truth is not None else "no"}', flush=True)

    overrides = list(args.param)
    if args.world_frame == 'auto':
        frame = bag_world_frame(args.bag)
        if frame is not None:
            overrides.insert(0, f'world_frame:={frame}')
    elif args.world_frame != 'params':
        overrides.insert(0, f'world_frame:={args.world_frame}')
    cmd = node_command() + ['--ros-args']
    for f in args.params_file:
        cmd += ['--params-file', f]
    for o in overrides:
        cmd += ['-p', o]
    log = tempfile.NamedTemporaryFile(prefix='attitude_estimator_', suffix='.log',
                                      delete=False)
    print(f'demo: ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]} (loopback); starting '
          f'{" ".join(cmd)}', flush=True)
    print(f'demo: node log: {log.name}', flush=True)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped

    rclpy.init()
    node = rclpy.create_node('attitude_demo')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    status = _Status(duration_s, sys.stdout.isatty())
    stamps, quats = [], []

    def on_pose(msg):
        o = msg.pose.orientation
        status.q = (o.x, o.y, o.z, o.w)
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        quats.append(status.q)

    def on_diag(msg):
        for s in msg.status:
            if s.name.startswith('attitude_estimator'):
                status.level = s.level[0] if isinstance(s.level, bytes) else int(s.level)
                status.message = s.message
                status.diag = {kv.key: kv.value for kv in s.values}

    node.create_subscription(PoseStamped, 'attitude/pose', on_pose,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    player = BagPlayer(node, messages)
    code = 0
    interrupted = False
    try:
        t0 = time.monotonic()
        up = False
        while time.monotonic() - t0 < args.startup_timeout and proc.poll() is None:
            up = player.wait_for_subscribers(executor, topics, timeout_s=0.2) and \
                node.count_publishers('attitude/pose') > 0
            if up:
                break
        if not up:
            print(f'demo: the node did not come up within {args.startup_timeout:g} s '
                  f'(exit code {proc.poll()}); its log:\n{_tail(log.name)}', file=sys.stderr)
            return 1
        end = time.monotonic() + 0.5  # let both ends finish matching
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        print(f'demo: node up after {time.monotonic() - t0:.1f} s; playing at speed '
              f'{args.speed:g}' + (' (as fast as possible, in lock step with the node)'
                                   if args.speed <= 0 else ''),
              flush=True)
        t_first = messages[0][1]
        sent = {'imu': 0}

        def on_message(i, topic, t):
            if topic == IMU_TOPIC:
                sent['imu'] += 1
            status.show((t - t_first) * 1e-9, len(stamps), sent['imu'])

        # As fast as possible = in lock step with the node (each IMU message waits for its
        # estimate), so that nothing is dropped from a subscription queue.
        player.play(executor, speed=args.speed, on_message=on_message,
                    wait_for=(lambda: len(stamps) >= sent['imu']) if args.speed <= 0 else None)
        # Drain: wait until every IMU message has an estimate or nothing more arrives.
        last_n, last_change = -1, time.monotonic()
        while time.monotonic() - last_change < 1.0 and len(stamps) < sent['imu']:
            executor.spin_once(timeout_sec=0.05)
            if len(stamps) != last_n:
                last_n, last_change = len(stamps), time.monotonic()
        status.show(duration_s, len(stamps), sent['imu'], force=True)
        status.end()
        if status.level is not None:
            print(f'demo: last diagnostics: {status.LEVELS.get(status.level)} '
                  f'"{status.message}"')
        print(f'demo: {len(stamps)} estimates for {sent["imu"]} IMU messages sent '
              f'({n_imu} in the played part of the bag)')
        if len(stamps) < sent['imu']:
            print(f'demo: {sent["imu"] - len(stamps)} IMU messages got no estimate: the node '
                  'did not keep up and its best-effort queue dropped them (lower SPEED, or '
                  'SPEED=0 for lock step)')
        if truth is not None and stamps:
            for line in rmse_report(np.array(stamps, dtype=np.int64), np.array(quats),
                                    truth['stamps_ns'], truth['q']):
                print(line)
        if not stamps:
            code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        interrupted = True
        status.end()
        print('demo: interrupted')
        code = 130
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        rc, killed = stop_process(proc)
        if killed:
            print('demo: the node did not stop within 10 s of SIGINT; killed',
                  file=sys.stderr)
        log.close()
        text = Path(log.name).read_text(errors='replace')
        clean = rc == 0 and 'Traceback' not in text
        if not interrupted:
            print(f'demo: node stopped with SIGINT: exit code {rc}'
                  + ('' if clean else f'; its log:\n{_tail(log.name)}'))
        if clean:
            os.unlink(log.name)
        elif code == 0:
            code = 1
    return code


def main(argv=None):
    """Run the demo from the command line; return the exit code."""
    args = build_parser().parse_args(argv)
    return run(args)


if __name__ == '__main__':
    sys.exit(main())
