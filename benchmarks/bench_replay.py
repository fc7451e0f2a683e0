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

Every figure is the best of ``--repeat`` runs (interleaved). Usage::

    .venv/bin/python benchmarks/bench_replay.py [BAG ...] [--repeat 3] [--sorted]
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
from estimator import replay  # noqa: E402

DEFAULT_BAGS = [ROOT.parent / 'shared' / 'data' / 'broad' / '02_undisturbed_slow_rotation_B',
                ROOT / 'bags' / 'auv_waves']
TOPICS = (replay.IMU_TOPIC, replay.MAG_TOPIC, replay.GT_TOPIC)


def decode_only(path):
    """Read and deserialise the replay's input topics with rosbags; return (s, count)."""
    t0 = time.perf_counter()
    n = 0
    with bagio.open_reader(path) as reader:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - t0, n


def full_replay(path, out_dir, stream=True):
    """Run the full replay with an output bag; return (wall s, filter s, result)."""
    out = Path(out_dir) / 'out'
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    result = replay.replay_bag(path, out, stream=stream)
    wall = time.perf_counter() - t0
    return wall, result.cpu_s, result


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


def bench(path, repeat, with_sorted):
    """Print the figures of one bag."""
    best = {}

    def keep(name, value):
        best[name] = min(best.get(name, float('inf')), value)

    with tempfile.TemporaryDirectory(prefix='bench_replay_') as tmp:
        for _ in range(repeat):
            s, n = decode_only(path)
            keep('decode-only', s)
            wall, filt, result = full_replay(path, tmp)
            keep('replay', wall)
            keep('filter', filt)
            keep('non-filter', wall - filt)
            if with_sorted:
                wall, filt, _ = full_replay(path, tmp, stream=False)
                keep('replay (sorted)', wall)
                keep('non-filter (sorted)', wall - filt)
    base = best['decode-only']
    print(f'\n{path.name}: {result.imu_count} IMU + {result.mag_count} mag + '
          f'{n - result.imu_count - result.mag_count} ground-truth messages, '
          f'best of {repeat}')
    print(f'  {"":22s} {"s":>8s} {"/ decode-only":>14s} {"us / message":>13s}')
    for name, s in best.items():
        print(f'  {name:22s} {s:8.3f} {s / base:14.2f} {s / n * 1e6:13.2f}')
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
    args = parser.parse_args(argv)
    bags = args.bags or [p for p in DEFAULT_BAGS if p.exists()]
    for path in bags:
        bench(path, max(1, args.repeat), args.with_sorted)
    return 0


if __name__ == '__main__':
    sys.exit(main())
