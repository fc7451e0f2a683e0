"""Benchmark ``estimator replay`` against a pass that only reads and decodes the bag.

For each bag, in one process and one run (so the baseline sees the same machine load):

- ``decode-only``: read every message of the replay's input topics (IMU, magnetometer,
  ground truth) with rosbags' ``AnyReader`` and deserialise each one with rosbags;
- ``replay``: the full ``estimator replay`` with ``--output`` (read, decode, filter, score,
  write the output bag), streamed (``replay_bag``);
- ``filter``: the time spent in the ``EstimatorCore`` calls and filter state reads during
  that replay (``ReplayResult.cpu_s``); ``non-filter`` = replay - filter;
- ``replay (sorted)`` (``--sorted``): the full-sort path (load every message with rosbags,
  serialise outputs with rosbags), the replay before the fast paths;
- per-message decode cost of the bulk decoder vs rosbags' deserialize on the same bytes.

Every figure is the best of ``--repeat`` runs (interleaved), after one untimed run of each
(``--no-warmup``: none), as wall time and as the process's CPU time (the machine's load
moves the first more). ``--params-file YAML`` (repeatable) replays with those settings, the
world frame as ``estimator replay`` chooses it. Usage::

    .venv/bin/python benchmarks/bench_replay.py [BAG ...] [--repeat 3] [--sorted] \
        [--params-file YAML]
"""

import argparse
from pathlib import Path
import shutil
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimator import bag as bagio  # noqa: E402
from estimator import malloc, replay  # noqa: E402

DEFAULT_BAGS = [ROOT.parent / 'shared' / 'data' / 'broad' / '02_undisturbed_slow_rotation_B',
                ROOT / 'bags' / 'auv_waves']
TOPICS = (replay.IMU_TOPIC, replay.MAG_TOPIC, replay.GT_TOPIC)


def decode_only(path):
    """Read and deserialise the replay's input topics with rosbags; return (s, cpu s, count)."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with bagio.open_reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - t0, time.process_time() - c0, n


def full_replay(path, out_dir, stream=True, settings=(None, None)):
    """Run the full replay with an output bag; return (wall s, cpu s, filter s, result)."""
    out = Path(out_dir) / 'out'
    shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    result = replay.replay_bag(path, out, *settings, stream=stream)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall, cpu, result.cpu_s, result


def decoder_costs(path):
    """Return {msgtype: (n, bulk us/msg, rosbags us/msg)} on the bag's own bytes."""
    raws = {}
    with bagio.open_reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            raws.setdefault(conn.msgtype, []).append(raw)
    out = {}
    for msgtype, rl in raws.items():
        t0 = time.perf_counter()
        for i in range(0, len(rl), replay.CHUNK_SIZE):
            bagio.decode_stamped(rl[i:i + replay.CHUNK_SIZE], msgtype)
        t1 = time.perf_counter()
        for r in rl:
            bagio.deserialize(r, msgtype)
        t2 = time.perf_counter()
        out[msgtype] = (len(rl), (t1 - t0) / len(rl) * 1e6, (t2 - t1) / len(rl) * 1e6)
    return out


def bench(path, repeat, with_sorted, params_files=(), warmup=True):
    """Print the figures of one bag."""
    best, cpu = {}, {}
    settings = (None, None)
    if params_files:
        fs, ns, note = replay.settings_for_bag(path, params_files)
        settings = (fs, ns)
        print(f'{path.name}: {", ".join(map(str, params_files))}; {note}')

    def keep(name, value, cpu_s=None):
        best[name] = min(best.get(name, float('inf')), value)
        if cpu_s is not None:
            cpu[name] = min(cpu.get(name, float('inf')), cpu_s)

    with tempfile.TemporaryDirectory(prefix='bench_replay_') as tmp:
        if warmup:
            decode_only(path)
            full_replay(path, tmp, settings=settings)
        for _ in range(repeat):
            s, c, n = decode_only(path)
            keep('decode-only', s, c)
            wall, c, filt, result = full_replay(path, tmp, settings=settings)
            keep('replay', wall, c)
            keep('filter', filt)
            keep('non-filter', wall - filt)
            if with_sorted:
                wall, c, filt, _ = full_replay(path, tmp, stream=False, settings=settings)
                keep('replay (sorted)', wall, c)
                keep('non-filter (sorted)', wall - filt)
    base, cbase = best['decode-only'], cpu['decode-only']
    print(f'\n{path.name}: {result.imu_count} IMU + {result.mag_count} mag + '
          f'{n - result.imu_count - result.mag_count} ground-truth messages, '
          f'best of {repeat}')
    print(f'  {"":22s} {"s":>8s} {"/ decode-only":>14s} {"us / message":>13s} '
          f'{"cpu s":>8s} {"/ decode-only":>14s}')
    for name, s in best.items():
        c = f'{cpu[name]:8.3f} {cpu[name] / cbase:14.2f}' if name in cpu else ''
        print(f'  {name:22s} {s:8.3f} {s / base:14.2f} {s / n * 1e6:13.2f} {c}')
    print(f'  filter per IMU step: {best["filter"] / result.imu_count * 1e6:.1f} us')
    for msgtype, (count, bulk, ros) in decoder_costs(path).items():
        print(f'  decode {msgtype:32s} bulk {bulk:6.2f} us/msg, rosbags {ros:6.2f} us/msg '
              f'({ros / bulk:.0f}x)')
    return best


def main(argv=None):
    """Run the benchmark on the given bags (default: BROAD 02 when present, auv_waves)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('bags', nargs='*', type=Path)
    parser.add_argument('--repeat', type=int, default=3)
    parser.add_argument('--sorted', action='store_true', dest='with_sorted',
                        help='also time the full-sort replay path')
    parser.add_argument('--params-file', action='append', default=[], metavar='YAML',
                        help='replay with these parameters (as estimator replay)')
    parser.add_argument('--no-warmup', action='store_false', dest='warmup',
                        help='no untimed first run of each pass')
    args = parser.parse_args(argv)
    malloc.keep_freed_memory()  # as the estimator command does (both passes run with it)
    bags = args.bags or [p for p in DEFAULT_BAGS if p.exists()]
    for path in bags:
        bench(path, max(1, args.repeat), args.with_sorted, args.params_file, args.warmup)
    return 0


if __name__ == '__main__':
    sys.exit(main())
