"""Replay a rosbag2 bag through the estimator, offline, and score it against ground truth.

Reads ``/imu/data_raw`` and ``/imu/mag`` (MCAP or sqlite3 storage) in header-stamp order (ties
keep the order in the bag) and feeds them to the same ``EstimatorCore`` the ROS node uses.
With ``--output`` it writes an MCAP bag with ``/attitude/pose`` (PoseStamped in the world
frame), ``/imu/data`` (the input Imu with orientation and its covariance filled in) and
``/diagnostics`` (every ``diagnostics_period`` s of bag time) and ``/tf`` (the world -> body
transform of every estimate, tf2_msgs/TFMessage). With a mounting (``mounting_*``) the
outputs are the body frame's (:mod:`estimator.mounting`). The bag is written under a
temporary name and renamed when complete, so a failed replay leaves nothing under the output
name.

When the bag has ``/ground_truth/pose`` the replay prints the sign-invariant attitude error
(RMSE, inclination and heading parts, maximum), the seed note's raw per-component metric, the
convergence time and the CPU time per filter step. With a BROAD sidecar
(``<bag>.broad.json`` beside the bag, or ``--broad-sidecar``) it also prints BROAD's score over
the movement intervals: 9D with the magnetometer, 6D (heading-aligned) without.

A replay stopped by SIGINT or SIGTERM removes its temporary bag and exits with 130 or 143;
one killed outright (SIGKILL) leaves only the temporary folder ``.<OUTPUT>.partial-<pid>-*``
beside the output, which the next replay to the same output removes (it prints one line).

Exit codes: 0 success, 2 bad arguments or unreadable input (one line on stderr), 130 after
SIGINT, 143 after SIGTERM.
"""

from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import shutil
import sys
import time

import numpy as np

from estimator import bag as bagio
from estimator import interrupt, mcapio, metrics
from estimator import mounting
from estimator import tf_bag
from estimator.cdr import encode_diagnostic_array
from estimator.core import EstimatorCore
from estimator.diagnostics import RateCheck, status_name
from estimator.filter import layout
from estimator.filter.kernel import covariance_flags, Events
from estimator.filter.layout import RECORD
from estimator.params import DEFAULT_NODE_NAME, merge_parameters
from estimator.settings import settings_from_parameters
from estimator.spill import ObjectLog, reblock, Spill, Table

IMU_TOPIC = '/imu/data_raw'
MAG_TOPIC = '/imu/mag'
GT_TOPIC = '/ground_truth/pose'
POSE_TOPIC = '/attitude/pose'
IMU_OUT_TOPIC = '/imu/data'
DIAG_TOPIC = '/diagnostics'
DIAG_NAME = status_name('/' + DEFAULT_NODE_NAME)  # the node's in the root namespace
DIAG_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'

_IMU, _MAG = 0, 1

# The convergence time is when the attitude error last rises above this.
CONVERGENCE_THRESHOLD_DEG = 2.0
# The honesty scores (NEES of the attitude error against the published covariance) leave out
# the first NEES_WARMUP_S seconds from the first estimate: the initial transient, while the
# attitude converges from one accelerometer sample and the biases from their priors, is not
# what a downstream fusion weights (BROAD's trials start with 26-45 s of rest).
NEES_WARMUP_S = 30.0

# A streamed replay keeps its per-estimate and ground-truth rows in chunks of RECORD_ROWS
# rows (200 and 40 bytes a row) in an anonymous temporary file, and its diagnostics (a few KB
# each) in blocks of DIAGNOSTICS_ITEMS; the scores are computed over blocks of SCORE_ROWS
# matched samples (their temporaries take a few hundred bytes a sample).
RECORD_ROWS = 8192
DIAGNOSTICS_ITEMS = 64
SCORE_ROWS = 4096

# The columns of ReplayResult.estimates and ReplayResult.truth.
ESTIMATE_COLUMNS = (('stamps_ns', np.int64, ()), ('q', float, (4,)), ('sigma', float, (3,)),
                    ('trace', float, ()), ('gyro_bias', float, (3,)),
                    ('accel_bias', float, (3,)), ('nis_accel', float, ()),
                    ('orientation_covariance', float, (9,)))
TRUTH_COLUMNS = (('gt_stamps_ns', np.int64, ()), ('gt_q', float, (4,)))


@dataclass
class ReplayInputs:
    """The messages of a bag, ready to replay.

    :param path: the bag.
    :param events: ``[(stamp_ns, kind, msg)]`` in stamp order, kind 0 = IMU, 1 = mag.
    :param gt_stamps_ns: (M,) int64 header stamps of the ground truth, or None.
    :param gt_q: (M, 4) x, y, z, w true body orientation in the world, or None.
    :param imu_frame_id: frame_id of the first IMU message.
    """

    path: Path
    events: list
    gt_stamps_ns: np.ndarray = None
    gt_q: np.ndarray = None
    imu_frame_id: str = ''
    imu_count: int = 0
    mag_count: int = 0
    topics: dict = field(default_factory=dict)


@dataclass
class ReplayResult:
    """What a replay produced: one row per estimate (= per accepted IMU message).

    The rows are in ``estimates`` (a ``Table`` of ``ESTIMATE_COLUMNS``), the ground truth in
    ``truth`` (``TRUTH_COLUMNS`` in stamp order, None without any) and the diagnostics in
    ``diagnostic_log``. A streamed replay keeps them in chunks in an anonymous temporary file
    (its memory does not grow with the bag) and scores them chunk by chunk; reading one of the
    array attributes below loads that table whole into memory (and keeps it there).
    ``close()`` frees the file early (it goes when the result is collected anyway).

    Array attributes: ``stamps_ns`` (N,) int64 IMU header stamps; ``q`` (N, 4) x, y, z, w
    estimated body orientation in the world frame; ``sigma`` (N, 3) attitude error std about
    the body axes, rad; ``trace`` (N,) trace of P; ``gyro_bias`` (N, 3) rad/s;
    ``accel_bias`` (N, 3) m/s^2; ``nis_accel`` (N,) NIS of the accelerometer update (nan when
    none); ``orientation_covariance`` (N, 9) the published attitude error covariance, rad^2,
    world axes, row-major; ``gt_stamps_ns`` (M,) int64 and ``gt_q`` (M, 4) the ground truth
    (None without); ``diagnostics`` ``[(stamp_ns, DiagnosticReport)]``.

    :param n_estimates: N.
    :param cpu_s: time spent in the core's calls (perf_counter), s.
    :param metrics: scores against the ground truth (empty without it).
    :param broad: BROAD scores (None without a sidecar).
    """

    estimates: Table
    counters: dict
    imu_count: int
    mag_count: int
    cpu_s: float
    filter_settings: object
    node_settings: object
    truth: Table = None
    diagnostic_log: ObjectLog = field(default_factory=ObjectLog)
    metrics: dict = field(default_factory=dict)
    broad: dict = None
    spill: Spill = None

    @property
    def n_estimates(self):
        """Return the number of estimates N."""
        return self.estimates.n

    @property
    def cpu_per_step_s(self):
        """Return the mean time in the core per IMU message, s."""
        return self.cpu_s / max(self.n_estimates, 1)

    def _truth(self, name):
        return None if self.truth is None else self.truth.arrays()[name]

    stamps_ns = property(lambda self: self.estimates.arrays()['stamps_ns'])
    q = property(lambda self: self.estimates.arrays()['q'])
    sigma = property(lambda self: self.estimates.arrays()['sigma'])
    trace = property(lambda self: self.estimates.arrays()['trace'])
    gyro_bias = property(lambda self: self.estimates.arrays()['gyro_bias'])
    accel_bias = property(lambda self: self.estimates.arrays()['accel_bias'])
    nis_accel = property(lambda self: self.estimates.arrays()['nis_accel'])
    orientation_covariance = property(
        lambda self: self.estimates.arrays()['orientation_covariance'])
    gt_stamps_ns = property(lambda self: self._truth('gt_stamps_ns'))
    gt_q = property(lambda self: self._truth('gt_q'))
    diagnostics = property(lambda self: self.diagnostic_log.items())

    def close(self):
        """Delete the temporary file of a streamed replay; rows not loaded are then gone."""
        if self.spill is not None:
            self.spill.close()


def _checked_topics(path, imu_topic, mag_topic, gt_topic, info=None):
    """Return the bag's ``{topic: (msgtype, count)}`` after checking its input topics.

    :param info: the bag's ``bag.bag_info`` when known already.
    :raises BagError: when the bag has no IMU topic or a topic has an unexpected type.
    """
    topics = (info or bagio.bag_info(path))['topics']
    if imu_topic not in topics:
        have = ', '.join(sorted(topics)) or 'no topics'
        raise bagio.BagError(f'{path}: no IMU topic {imu_topic} in the bag (it has {have})')
    for topic, want in ((imu_topic, bagio.IMU), (mag_topic, bagio.MAG), (gt_topic, bagio.POSE)):
        if topic in topics and topics[topic][0] != want:
            raise bagio.BagError(f'{path}: topic {topic} has type {topics[topic][0]}, '
                                 f'expected {want}')
    return topics


def load_inputs(path, imu_topic=IMU_TOPIC, mag_topic=MAG_TOPIC, gt_topic=GT_TOPIC):
    """Read the IMU, magnetometer and ground-truth messages of a bag.

    :param path: the bag folder (MCAP or sqlite3).
    :raises BagError: when the bag cannot be read or has no IMU topic.
    """
    path = Path(path)
    topics = _checked_topics(path, imu_topic, mag_topic, gt_topic)
    wanted = [t for t in (imu_topic, mag_topic, gt_topic) if t in topics]
    events, gt_stamps, gt_q = [], [], []
    seq = 0
    for topic, _, msg in bagio.iter_messages(path, wanted):
        st = msg.header.stamp
        t = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        if topic == imu_topic:
            events.append((t, seq, _IMU, msg))
        elif topic == mag_topic:
            events.append((t, seq, _MAG, msg))
        else:
            o = msg.pose.orientation
            gt_stamps.append(t)
            gt_q.append((o.x, o.y, o.z, o.w))
        seq += 1
    events.sort(key=lambda e: (e[0], e[1]))
    imu_events = [e for e in events if e[2] == _IMU]
    if not imu_events:
        raise bagio.BagError(f'{path}: the IMU topic {imu_topic} has no messages')
    inputs = ReplayInputs(
        path=path, events=[(t, k, m) for t, _, k, m in events],
        imu_frame_id=imu_events[0][3].header.frame_id, imu_count=len(imu_events),
        mag_count=len(events) - len(imu_events), topics=topics)
    if gt_stamps:
        order = np.argsort(np.asarray(gt_stamps, dtype=np.int64), kind='stable')
        inputs.gt_stamps_ns = np.asarray(gt_stamps, dtype=np.int64)[order]
        inputs.gt_q = np.asarray(gt_q, dtype=float).reshape(-1, 4)[order]
    return inputs


def sidecar_path(bag_path):
    """Return the BROAD sidecar ``<bag>.broad.json`` beside a bag, or None when absent."""
    p = Path(str(Path(bag_path)).rstrip('/') + '.broad.json')
    return p if p.is_file() else None


def _diag_array(stamp, report, hardware_id, frame_id=''):
    """Return a ``diagnostic_msgs/DiagnosticArray`` with one status of ``report``."""
    t = bagio.TYPESTORE.types
    status = t['diagnostic_msgs/msg/DiagnosticStatus'](
        level=int(report.level), name=DIAG_NAME, message=report.message,
        hardware_id=hardware_id,
        values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in report.values])
    return t[DIAG_ARRAY](header=bagio.header(stamp, frame_id), status=[status])


def _output_writer(output, input_path, fs, ns, overwrite):
    """Return the ``BagWriter`` of a replay's output bag (MCAP, settings in its metadata).

    :raises ValueError: when the output would be the input bag.
    """
    if Path(output).resolve() == Path(input_path).resolve():
        raise ValueError('the output bag must not be the input bag')
    return bagio.BagWriter(output, storage='mcap', overwrite=overwrite,
                           custom_data={'estimator.replay.input': str(input_path),
                                        'estimator.replay.settings': settings_dict(fs, ns)})


class _OutputBag:
    """The replay's output topics on an open ``BagWriter``.

    :param writer: the open ``BagWriter``.
    :param fs: the ``FilterSettings`` (world frame).
    :param ns: the ``NodeSettings`` (frame ids, mounting).
    """

    def __init__(self, writer, fs, ns):
        self.w = writer
        self.world = mounting.world_frame_id(fs.world_frame, ns.world_frame_id)
        self.mounting = mounting.Mounting.from_settings(ns)
        writer.add_topic(POSE_TOPIC, bagio.POSE)
        writer.add_topic(IMU_OUT_TOPIC, bagio.IMU)
        writer.add_topic(DIAG_TOPIC, DIAG_ARRAY)
        writer.add_topic(tf_bag.TF_TOPIC, tf_bag.TF_MESSAGE)

    def estimate(self, est):
        est = self.mounting.estimate(est)
        t = est.stamp_ns
        self.w.write(POSE_TOPIC, t, bagio.pose_msg(t, self.world, est.orientation))
        self.w.write(tf_bag.TF_TOPIC, t,
                     tf_bag.tf_message(t, self.world, est.frame_id, est.orientation))
        self.w.write(IMU_OUT_TOPIC, t, bagio.imu_msg(
            t, est.frame_id, est.angular_velocity, est.linear_acceleration,
            orientation=est.orientation, orientation_cov=est.orientation_covariance,
            gyro_cov=est.angular_velocity_covariance,
            accel_cov=est.linear_acceleration_covariance))

    def diagnostics(self, t, report, hardware_id):
        self.w.write(DIAG_TOPIC, t, _diag_array(t, report, hardware_id))


def _progress(total, enabled):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a pinned dependency
        return None
    return tqdm(total=total, unit='msg', file=sys.stderr, leave=False, mininterval=0.5)


def run_inputs(inputs, filter_settings=None, node_settings=None, output=None,
               progress=False, overwrite=False, sidecar=None, hardware_id=None):
    """Replay loaded inputs through a fresh ``EstimatorCore``; return a ``ReplayResult``.

    The full-sort path: the inputs are all in memory already, and so are the result's rows
    (its tables are in memory; the scores are computed as for a streamed replay).

    :param inputs: ``ReplayInputs`` from ``load_inputs``.
    :param output: path of the MCAP bag to write, or None to write nothing.
    :param progress: show a tqdm bar on stderr.
    :param sidecar: BROAD sidecar path, or None (no BROAD score).
    :param hardware_id: DiagnosticStatus.hardware_id (default: the IMU frame_id).
    """
    core = EstimatorCore(filter_settings, node_settings)
    fs, ns = core.filter.settings, core.node_settings
    rate = RateCheck.from_settings(ns)
    estimates = Table(ESTIMATE_COLUMNS, None, RECORD_ROWS)
    (stamps, qs, sig, trace, bg, ba, nis, ocov), _ = estimates.reserve(inputs.imu_count)
    period_ns = int(round(ns.diagnostics_period * 1e9))
    hw = hardware_id if hardware_id is not None else (inputs.imu_frame_id or 'imu')
    diags = []
    cpu_ns = 0
    k = 0
    clock = time.perf_counter_ns
    f = core.filter
    bar = _progress(len(inputs.events), progress)

    def run(out):
        nonlocal cpu_ns, k
        next_diag = inputs.events[0][0]
        for i, (t, kind, msg) in enumerate(inputs.events):
            while t >= next_diag:
                if t - next_diag > 100 * period_ns:
                    next_diag = t
                report = rate.apply(core.diagnostic_status(next_diag), core.imu_count,
                                    next_diag)
                diags.append((next_diag, report))
                if out is not None:
                    out.diagnostics(next_diag, report, hw)
                next_diag += period_ns
            if kind == _IMU:
                c0 = clock()
                est = core.on_imu(msg)
                cpu_ns += clock() - c0
                if est is None:
                    continue
                stamps[k] = t
                qs[k] = est.orientation
                sig[k] = f.attitude_sigma
                trace[k] = f.trace_P
                bg[k] = f.gyro_bias
                ba[k] = f.accel_bias
                nis[k] = core.last_nis_accel
                ocov[k] = est.orientation_covariance
                k += 1
                if out is not None:
                    out.estimate(est)
            else:
                c0 = clock()
                core.on_mag(msg)
                cpu_ns += clock() - c0
            if bar is not None and i % 1000 == 0:
                bar.update(1000 if i else 0)

    try:
        if output is not None:
            with _output_writer(output, inputs.path, fs, ns, overwrite) as w:
                run(_OutputBag(w, fs, ns))
        else:
            run(None)
    finally:
        if bar is not None:
            bar.close()
    estimates.commit(k)
    truth = None if inputs.gt_q is None else \
        Table.from_arrays(TRUTH_COLUMNS, (inputs.gt_stamps_ns, inputs.gt_q), RECORD_ROWS)
    result = ReplayResult(
        estimates=estimates, counters=dict(core.counters), imu_count=inputs.imu_count,
        mag_count=inputs.mag_count, cpu_s=cpu_ns * 1e-9, filter_settings=fs,
        node_settings=ns, truth=truth, diagnostic_log=ObjectLog(items=diags))
    return _scored(result, sidecar)


def replay_bag(input_bag, output=None, filter_settings=None, node_settings=None, *,
               imu_topic=IMU_TOPIC, mag_topic=MAG_TOPIC, gt_topic=GT_TOPIC,
               sidecar='auto', progress=False, overwrite=False, stream=True):
    """Replay a bag; return a ``ReplayResult``.

    With ``stream`` (default) the bag is read in chunks (``run_stream``: memory does not grow
    with the bag; the result's rows are kept in a temporary file and loaded when one of its
    array attributes is read); a bag whose header stamps lag their log times by more than
    ``REORDER_WINDOW_NS`` is replayed again from a full sort (``run_inputs``, which holds
    every message and every result row in memory). Both give the same result and the same
    output bag.

    :param input_bag: the bag folder (MCAP or sqlite3).
    :param output: the MCAP bag to write, or None to write nothing.
    :param filter_settings: ``FilterSettings`` (default: defaults).
    :param node_settings: ``NodeSettings`` (default: defaults).
    :param sidecar: BROAD sidecar path, ``'auto'`` (``<bag>.broad.json`` if present) or None.
    :param stream: read in chunks (``run_stream``) instead of loading every message first.
    :raises BagError: on an unreadable bag or one without the IMU topic.
    """
    if sidecar == 'auto':
        sidecar = sidecar_path(input_bag)
    if stream:
        try:
            return run_stream(input_bag, filter_settings, node_settings, output=output,
                              progress=progress, overwrite=overwrite, sidecar=sidecar,
                              imu_topic=imu_topic, mag_topic=mag_topic, gt_topic=gt_topic)
        except _OutOfOrder:
            pass  # header stamps too far out of log-time order: sort the whole bag instead
    inputs = load_inputs(input_bag, imu_topic, mag_topic, gt_topic)
    return run_inputs(inputs, filter_settings, node_settings, output=output, progress=progress,
                      overwrite=overwrite, sidecar=sidecar)


# --- streaming replay ----------------------------------------------------------------------

# Messages read per batch (at most), and how far (ns) a header stamp may lag its log time in a
# streamed replay; a bag that breaks this is replayed from a full sort (same result, more
# memory).
CHUNK_SIZE = 8192
REORDER_WINDOW_NS = 2_000_000_000


class _OutOfOrder(Exception):
    """A header stamp arrived after later stamps were already replayed."""


def _decoder(reader, conn):
    """Return ``raws -> (stamps, frame_ids, values)`` for one connection of an open reader."""
    fast = bagio.same_definition(reader.typestore, conn.msgtype)

    def deser(raw, msgtype):
        try:
            return reader.deserialize(raw, msgtype)
        except Exception as err:  # noqa: B902 - any decoder failure is a corrupt message
            raise bagio.BagError(f'cannot decode a {msgtype} message: '
                                 f'{bagio._one_line(err)}') from None

    def decode(raws):
        st, ids, vals, _ = bagio.decode_stamped(raws, conn.msgtype, deser, fast=fast)
        return st, ids, vals
    return decode


def _rosbags_batches(path, wanted):
    """Yield ``_raw_batches``' batches read with rosbags, ``CHUNK_SIZE`` messages at a time."""
    decoders = {}
    for reader, chunk in bagio.iter_raw_chunks(path, wanted, CHUNK_SIZE):
        by_conn = {}
        for i, (conn, _, raw) in enumerate(chunk):
            entry = by_conn.get(conn.id)
            if entry is None:
                entry = by_conn[conn.id] = (conn, [], [])
            entry[1].append(i)
            entry[2].append(raw)
        groups = []
        for conn, idx, raws in by_conn.values():
            dec = decoders.get(conn.id)
            if dec is None:
                dec = decoders[conn.id] = _decoder(reader, conn)
            groups.append((conn.topic, np.asarray(idx, dtype=np.int64), raws, dec))
        yield chunk[-1][1], len(chunk), groups


def _mcap_batches(fast, chunks, wanted):
    """Yield ``_raw_batches``' batches of an ``mcapio.McapBag`` (MCAP chunks, cut in batches)."""
    cids = fast.channel_ids(wanted)
    decoders = {cid: (lambda raws, t=fast.topics[topic][0]: bagio.decode_stamped(raws, t)[:3])
                for cid, topic in cids.items()}
    for chunk in chunks:
        log_all, chan_all, offs_all, lens_all, data = fast.read_chunk(chunk, cids)
        for a in range(0, len(log_all), CHUNK_SIZE):
            log, chan = log_all[a:a + CHUNK_SIZE], chan_all[a:a + CHUNK_SIZE]
            offs, lens = offs_all[a:a + CHUNK_SIZE], lens_all[a:a + CHUNK_SIZE]
            groups = []
            for cid, topic in cids.items():
                idx = np.flatnonzero(chan == cid)
                if not len(idx):
                    continue
                n = lens[idx]
                if np.all(n == n[0]):  # one length: the messages as rows of a table
                    raws = mcapio.rows_at(data, offs[idx], int(n[0]))
                else:
                    raws = [data[o:o + k].tobytes()
                            for o, k in zip(offs[idx].tolist(), n.tolist())]
                groups.append((topic, idx, raws, decoders[cid]))
            yield int(log[-1]), len(log), groups


def _raw_batches(path, wanted, fast=None, chunks=None):
    """Yield the messages of ``wanted`` topics in rosbags' order, a batch at a time.

    A batch is ``(log time of its last message, message count m, groups)``, a group
    ``(topic, idx (j,) positions in the batch, raws, decode)``: the topic's messages of the
    batch (a list of CDR bytes or a (j, L) uint8 table) and ``decode(raws) -> (stamps, frame
    ids, values)``. Read with numpy from the MCAP chunks (``fast``, an ``mcapio.McapBag``, and
    its ``chunks`` plan) or with rosbags (``fast`` None).
    """
    if fast is not None:
        return _mcap_batches(fast, chunks, wanted)
    return _rosbags_batches(path, wanted)


def _stream_events(path, imu_topic, mag_topic, gt_topic, topics, gt_sink, frame_ids,
                   fast=None, chunks=None):
    """Yield batches of IMU and magnetometer events in header-stamp order (ties: bag order).

    A batch is ``(stamps (m,) int64, kinds (m,) int8, frame codes (m,) int32, (table, rows))``:
    the events' values are ``table[rows]``, a (k, 37) float table and (m,) row indices into it
    (the rows are gathered only where used; a magnetometer event uses the first 12 columns);
    ``frame_ids`` (a list, filled here) maps
    a code to its frame_id. Ground-truth poses go to ``gt_sink(stamps, q, log_ns)``, with the
    log time of the chunk's last message. Raises ``_OutOfOrder`` when a stamp arrives that is
    older than one already yielded. ``fast``, ``chunks``: see ``_raw_batches``.
    """
    wanted = [t for t in (imu_topic, mag_topic, gt_topic) if t in topics]
    kind_of = {imu_topic: _IMU, mag_topic: _MAG}
    codes = {}
    pend = (np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64),
            np.empty(0, dtype=np.int8), np.empty(0, dtype=np.int32), np.empty((0, 37)))
    last_out = None
    seq0 = 0

    def code_of(ids):
        first = ids[0]
        if ids.count(first) == len(ids):
            c = codes.get(first)
            if c is None:
                c = codes[first] = len(frame_ids)
                frame_ids.append(first)
            return np.full(len(ids), c, dtype=np.int32)
        out = np.empty(len(ids), dtype=np.int32)
        for i, x in enumerate(ids):
            c = codes.get(x)
            if c is None:
                c = codes[x] = len(frame_ids)
                frame_ids.append(x)
            out[i] = c
        return out

    for last_log, m, groups in _raw_batches(path, wanted, fast, chunks):
        parts = [[x] for x in pend]
        for topic, idx, raws, dec in groups:
            st, ids, vals = dec(raws)
            if topic == gt_topic:
                gt_sink(st, vals[:, 3:7], last_log)
                continue
            if last_out is not None and st.min() < last_out:
                raise _OutOfOrder()
            kind = kind_of[topic]
            parts[0].append(st)
            parts[1].append(seq0 + idx)
            parts[2].append(np.full(len(st), kind, dtype=np.int8))
            parts[3].append(code_of(ids))
            if kind != _IMU:  # the magnetometer's 12 columns, zero-padded to 37
                padded = np.zeros((len(vals), 37))
                padded[:, :vals.shape[1]] = vals
                vals = padded
            parts[4].append(vals)
        seq0 += m
        t_all, seq_all, k_all, c_all, v_all = (np.concatenate(x) for x in parts)
        order = np.lexsort((seq_all, t_all))
        horizon = last_log - REORDER_WINDOW_NS
        n_out = int(np.searchsorted(t_all[order], horizon, side='right'))
        out, keep = order[:n_out], order[n_out:]
        if n_out:
            last_out = int(t_all[out[-1]])
            yield t_all[out], k_all[out], c_all[out], (v_all, out)
        pend = (t_all[keep], seq_all[keep], k_all[keep], c_all[keep], v_all[keep])
    if len(pend[0]):
        yield pend[0], pend[2], pend[3], (pend[4], np.arange(len(pend[0])))


def _by_frame(stamps, ids, encode):
    """Return ``encode(stamps, frame_id, rows)`` of each frame id's rows, in row order."""
    m = len(stamps)
    if m and all(x == ids[0] for x in ids):
        return encode(stamps, ids[0], slice(None))
    out = [None] * m
    for fid in set(ids):
        sel = [j for j in range(m) if ids[j] == fid]
        for j, raw in zip(sel, encode(stamps[sel], fid, sel)):
            out[j] = raw
    return out


class _FastOutput(_OutputBag):
    """The replay's output topics, serialised in bulk per batch (bytes equal rosbags')."""

    def write_batch(self, stamps, ids, imu_vals, diags_before):
        """Write one batch: estimates (stamps, frame ids, (m, 37) output Imu fields).

        :param diags_before: ``[(j, t, report, hw)]``: diagnostics written before estimate j.
        """
        m = len(stamps)
        imu_vals, ids = self.mounting.output_rows(imu_vals, ids)
        if m and ids.count(ids[0]) == m:
            self._write_tables(stamps, ids[0], imu_vals, diags_before)
            return
        pose_vals = np.zeros((m, 7))
        pose_vals[:, 3:7] = imu_vals[:, 0:4]
        poses = bagio.encode_stamped(stamps, self.world, pose_vals, bagio.POSE)
        imus = _by_frame(stamps, ids, lambda st, fid, sel: bagio.encode_stamped(
            st, fid, imu_vals[sel], bagio.IMU))
        tfs = _by_frame(stamps, ids, lambda st, fid, sel: tf_bag.encode_tf(
            st, self.world, fid, imu_vals[sel, 0:4]))
        items = []
        add = items.append
        d = 0
        tl = stamps.tolist()
        for j in range(m):
            while d < len(diags_before) and diags_before[d][0] <= j:
                add(self._diag(*diags_before[d][1:]))
                d += 1
            add((POSE_TOPIC, tl[j], poses[j]))
            add((tf_bag.TF_TOPIC, tl[j], tfs[j]))
            add((IMU_OUT_TOPIC, tl[j], imus[j]))
        for item in diags_before[d:]:
            add(self._diag(*item[1:]))
        self.w.write_raw_many(items)

    def _write_tables(self, stamps, frame_id, imu_vals, diags_before):
        """Do ``write_batch`` for estimates of one frame id, as tables of CDR rows."""
        m = len(stamps)
        pose_vals = np.zeros((m, 7))
        pose_vals[:, 3:7] = imu_vals[:, 0:4]
        stamps = np.asarray(stamps, dtype=np.int64)
        rows = ((POSE_TOPIC, bagio.encode_stamped(stamps, self.world, pose_vals, bagio.POSE,
                                                  as_rows=True)),
                (tf_bag.TF_TOPIC, tf_bag.encode_tf(stamps, self.world, frame_id,
                                                   imu_vals[:, 0:4], as_rows=True)),
                (IMU_OUT_TOPIC, bagio.encode_stamped(stamps, frame_id, imu_vals, bagio.IMU,
                                                     as_rows=True)))
        diags = [(j,) + self._diag(t, report, hw) for j, t, report, hw in diags_before]
        self.w.write_tables([(topic, stamps, r) for topic, r in rows], diags)

    def _diag(self, t, report, hardware_id):
        """Return the write item of ``_diag_array``'s message (bytes equal rosbags')."""
        return DIAG_TOPIC, t, encode_diagnostic_array(t, '', [(
            report.level, DIAG_NAME, report.message, hardware_id, report.values)])


def run_stream(input_bag, filter_settings=None, node_settings=None, output=None,
               progress=False, overwrite=False, sidecar=None, hardware_id=None, *,
               imu_topic=IMU_TOPIC, mag_topic=MAG_TOPIC, gt_topic=GT_TOPIC):
    """Replay a bag read in chunks (bulk CDR decoding and encoding); return a ``ReplayResult``.

    Same result and output as ``run_inputs(load_inputs(...))`` for a bag whose header stamps
    lag their log times by at most ``REORDER_WINDOW_NS``; raises ``_OutOfOrder`` otherwise
    (``replay_bag`` then falls back). Memory does not grow with the bag: it holds one chunk
    of messages, and the result's rows (estimates, ground truth, diagnostics) go in chunks to
    an anonymous temporary file (``ReplayResult``), from which the scores are computed chunk
    by chunk. The file is closed on any exception; the arrays of the result are loaded from it
    only when read. Ground truth whose stamps lag their log times by more than
    ``REORDER_WINDOW_NS`` is sorted in memory instead (same result).
    """
    spill = Spill()
    try:
        return _run_stream(spill, Path(input_bag), filter_settings, node_settings, output,
                           progress, overwrite, sidecar, hardware_id, imu_topic, mag_topic,
                           gt_topic)
    except BaseException:
        spill.close()
        raise


class _TruthSink:
    """The ground truth of a streamed replay, put in stamp order (ties: bag order) as it comes.

    A pose goes to a spilled ``Table`` once the log time is ``REORDER_WINDOW_NS`` past its
    stamp. A pose older than one already there (its stamp lags its log time by more) makes
    the sink keep the rest in memory and sort all of it at the end: the same order as one
    stable sort of every pose, with memory growing with the ground truth.
    """

    def __init__(self, spill):
        self.table = Table(TRUTH_COLUMNS, spill, RECORD_ROWS)
        self._pend = (np.empty(0, dtype=np.int64), np.empty((0, 4)))
        self._last = None
        self._late = None

    def add(self, stamps, q, log_ns):
        """Take poses (``stamps`` (m,) int64 ns, ``q`` (m, 4)) of a chunk logged up to log_ns."""
        if self._late is not None:
            self._late.append((stamps, np.array(q)))
            return
        st = np.concatenate((self._pend[0], stamps))
        qq = np.concatenate((self._pend[1], q))
        order = np.argsort(st, kind='stable')
        st, qq = st[order], qq[order]
        if self._last is not None and len(st) and st[0] < self._last:
            self._late = [(st, qq)]
            return
        n_out = int(np.searchsorted(st, log_ns - REORDER_WINDOW_NS, side='right'))
        if n_out:
            self.table.append((st[:n_out], qq[:n_out]))
            self._last = int(st[n_out - 1])
        self._pend = (st[n_out:], qq[n_out:])

    def finish(self):
        """Return the ground truth as a ``Table`` in stamp order, or None without any."""
        if self._late is None:
            self.table.append(self._pend)
            self.table.seal()
            table = self.table
        else:
            done = self.table.arrays()
            st = np.concatenate([done['gt_stamps_ns']] + [x for x, _ in self._late])
            qq = np.concatenate([done['gt_q']] + [x for _, x in self._late])
            order = np.argsort(st, kind='stable')
            table = Table.from_arrays(TRUTH_COLUMNS, (st[order], qq[order]), RECORD_ROWS)
        return table if table.n else None


def _batch_events(kinds, stamps, vals, use_message_covariance):
    """Return a batch of the stream (``_stream_events``' columns) as kernel ``Events``.

    IMU rows: gyro in columns 13..15, its covariance 16..24, accelerometer 25..27, its
    covariance 28..36; magnetometer rows: field 0..2, covariance 3..11.

    :param vals: ``(table, rows)``: the events' values are ``table[rows]`` (see
        ``_stream_events``); only the columns used are gathered.
    """
    table, idx = vals
    imu = kinds == _IMU
    values = np.empty((len(kinds), 6))
    values[:, 0:3] = np.where(imu[:, None], table[idx, 13:16], table[idx, 0:3])
    values[:, 3:6] = np.where(imu[:, None], table[idx, 25:28], 0.0)
    flags = np.where(imu & (table[idx, 16] == -1.0), layout.FLAG_NO_GYRO, 0)
    flags |= np.where(imu & (table[idx, 28] == -1.0), layout.FLAG_NO_ACCEL, 0)
    covs = None
    if use_message_covariance:
        raw = np.where(imu[:, None], table[idx, 28:37], table[idx, 3:12])
        cov_flags, covs = covariance_flags(raw)
        flags |= cov_flags
    return Events.from_arrays(kinds, stamps, values, flags, covs)


def _run_stream(spill, path, filter_settings, node_settings, output, progress, overwrite,
                sidecar, hardware_id, imu_topic, mag_topic, gt_topic):
    """Do ``run_stream`` with the result's rows in ``spill``."""
    fast = mcapio.open_bag(path)
    try:
        return _run_stream_bag(spill, path, fast, filter_settings, node_settings, output,
                               progress, overwrite, sidecar, hardware_id, imu_topic,
                               mag_topic, gt_topic)
    finally:
        if fast is not None:
            fast.file.close()


def _run_stream_bag(spill, path, fast, filter_settings, node_settings, output, progress,
                    overwrite, sidecar, hardware_id, imu_topic, mag_topic, gt_topic):
    """Do ``_run_stream`` with the bag opened by ``mcapio.open_bag`` (None: rosbags)."""
    topics = _checked_topics(path, imu_topic, mag_topic, gt_topic,
                             None if fast is None else fast.info())
    if topics[imu_topic][1] == 0:
        raise bagio.BagError(f'{path}: the IMU topic {imu_topic} has no messages')
    chunks = None
    if fast is not None:
        chunks = fast.plan([t for t in (imu_topic, mag_topic, gt_topic) if t in topics])
        if chunks is None:  # chunks that overlap in log time: rosbags merges them
            fast = None
    core = EstimatorCore(filter_settings, node_settings)
    fs, ns = core.filter.settings, core.node_settings
    rate = RateCheck.from_settings(ns)
    estimates = Table(ESTIMATE_COLUMNS, spill, RECORD_ROWS)
    truth = _TruthSink(spill)
    period_ns = int(round(ns.diagnostics_period * 1e9))
    diags = ObjectLog(spill, DIAGNOSTICS_ITEMS)
    state = {'cpu_ns': 0, 'imu': 0, 'mag': 0}
    clock = time.perf_counter_ns
    total = sum(topics[t][1] for t in (imu_topic, mag_topic) if t in topics)
    bar = _progress(total, progress)

    def run(out):
        cpu_ns, n_imu, n_mag = 0, 0, 0
        next_diag, hw = None, hardware_id
        frame_ids = []
        for bt, bk, bc, bv in _stream_events(path, imu_topic, mag_topic, gt_topic, topics,
                                             truth.add, frame_ids, fast, chunks):
            if next_diag is None:
                next_diag = int(bt[0])
                if hw is None:
                    first_imu = np.flatnonzero(bk == _IMU)
                    hw = (frame_ids[bc[first_imu[0]]] if len(first_imu) else '') or 'imu'
            events = _batch_events(bk, bt, bv, ns.use_message_covariance)
            n_imu += int(np.count_nonzero(bk == _IMU))
            n_mag += len(bk) - int(np.count_nonzero(bk == _IMU))
            # the diagnostics due in this batch: report times, and the events before each
            stops, due, i, n = [], [], 0, len(bt)
            while i < n:
                j = i + int(np.searchsorted(bt[i:], next_diag, side='left'))
                if j == n:
                    break
                t = int(bt[j])
                times = []
                while t >= next_diag:
                    if t - next_diag > 100 * period_ns:
                        next_diag = t
                    times.append(next_diag)
                    next_diag += period_ns
                stops.append(j)
                due.append(times)
                i = j
            reports = []
            diag_ns = [0]

            def report(k):
                d0 = clock()
                for td in due[k]:
                    rep = rate.apply(core.diagnostic_status(td), core.imu_count, td)
                    diags.append((td, rep))
                    reports.append((stops[k], td, rep))
                diag_ns[0] += clock() - d0

            c0 = clock()
            res, estimated = core.run_events(events, stops=stops, on_stop=report)
            cpu_ns += clock() - c0 - diag_ns[0]
            if estimated.all():  # the common case: views, no copies
                rec, rows = res.record[:, 0], res.record_events
            else:
                rec, rows = res.record[estimated, 0], res.record_events[estimated]
            n_before = np.searchsorted(rows, [j for j, _, _ in reports], side='left')
            dbefore = [(int(nb), td, rep, hw) for nb, (_, td, rep) in zip(n_before, reports)]
            (stamps, qs, sig, trace, bg, ba, nis, ocov), k0 = estimates.reserve(len(rows))
            k = k0 + len(rows)
            stamps[k0:k] = bt[rows]
            qs[k0:k] = rec[:, RECORD.slice('q')]
            sig[k0:k] = rec[:, RECORD.slice('attitude_sigma')]
            trace[k0:k] = rec[:, RECORD.offset['trace_P']]
            bg[k0:k] = rec[:, RECORD.slice('gyro_bias')]
            ba[k0:k] = rec[:, RECORD.slice('accel_bias')]
            nis[k0:k] = rec[:, RECORD.offset['nis_accel']]
            ocov[k0:k] = rec[:, RECORD.slice('orientation_covariance')]
            if out is not None:
                vals = bv[0][bv[1][rows]]
                vals[:, 0:4] = qs[k0:k]
                vals[:, 4:13] = ocov[k0:k]
                codes = bc[rows]
                ids = [frame_ids[codes[0]]] * len(codes) if len(codes) and np.all(
                    codes == codes[0]) else [frame_ids[c] for c in codes.tolist()]
                out.write_batch(stamps[k0:k], ids, vals, dbefore)
            estimates.commit(k - k0)
            if bar is not None:
                bar.update(len(bt))
        state.update(cpu_ns=cpu_ns, imu=n_imu, mag=n_mag)

    try:
        if output is not None:
            with _output_writer(output, path, fs, ns, overwrite) as w:
                run(_FastOutput(w, fs, ns))
        else:
            run(None)
    finally:
        if bar is not None:
            bar.close()
    estimates.seal()
    result = ReplayResult(
        estimates=estimates, counters=dict(core.counters), imu_count=state['imu'],
        mag_count=state['mag'], cpu_s=state['cpu_ns'] * 1e-9, filter_settings=fs,
        node_settings=ns, truth=truth.finish(), diagnostic_log=diags, spill=spill)
    return _scored(result, sidecar)


# --- scoring --------------------------------------------------------------------------------

def _scored(result, sidecar):
    """Fill in the scores of a replay with ground truth (and BROAD's with a sidecar)."""
    if result.truth is not None:
        result.metrics = score(result)
        if sidecar is not None:
            result.broad = broad_score(result, sidecar)
    return result


def matched_truth(result):
    """Return ``(index into the estimates, true q, unmatched count)`` of the ground truth.

    A ground-truth message is matched to the estimate with exactly its stamp; the index (n,)
    and the true quaternions (n, 4) are those of the matched samples, the count is how many
    ground-truth samples had no estimate of their stamp.
    """
    stamps = result.stamps_ns
    idx = np.searchsorted(stamps, result.gt_stamps_ns)
    idx_c = np.minimum(idx, max(len(stamps) - 1, 0))
    ok = (idx < len(stamps)) & (stamps[idx_c] == result.gt_stamps_ns) if len(stamps) else \
        np.zeros(len(result.gt_stamps_ns), dtype=bool)
    return idx_c[ok], result.gt_q[ok], int(np.count_nonzero(~ok))


def _match(stamps, q, e_st, e_cols, last):
    """Return one batch of ``_truth_matches`` from truth rows and the estimates at hand.

    :param e_cols: the estimates' columns (arrays of len(e_st) rows) to take the rows of.
    """
    if not len(e_st):
        return (stamps, q, np.zeros(len(stamps), dtype=bool), e_st) + tuple(e_cols)
    if last:
        pos = np.maximum(np.searchsorted(e_st, stamps, side='right') - 1, 0)
    else:
        pos = np.minimum(np.searchsorted(e_st, stamps), len(e_st) - 1)
    ok = e_st[pos] == stamps
    sel = pos[ok]
    if len(sel) and sel[-1] - sel[0] == len(sel) - 1 and np.all(sel[1:] - sel[:-1] == 1):
        sel = slice(int(sel[0]), int(sel[-1]) + 1)  # consecutive rows: views, no copies
    return (stamps, q, ok, e_st[sel]) + tuple(c[sel] for c in e_cols)


def _truth_matches(result, last=False, with_cov=False):
    """Yield the ground truth in stamp order, batch by batch, with the estimate of each stamp.

    A batch is ``(stamps (m,) int64, true q (m, 4), matched (m,) bool, estimate stamps (j,),
    estimate q (j, 4))``, the last two for the j matched rows, in order. Of several estimates
    with one stamp the first is taken (``last``: the last one), as ``matched_truth`` (and
    ``metrics.broad_rmse``) do. A merge over the chunks of both tables, one chunk of each in
    memory: a replay's estimates are in stamp order (it feeds the core in stamp order).
    ``with_cov``: each batch also has the estimates' orientation covariances (j, 9).

    :raises ValueError: when the estimate stamps decrease.
    """
    names = ('stamps_ns', 'q', 'orientation_covariance') if with_cov else ('stamps_ns', 'q')
    chunks = (tuple(c) for c in result.estimates.chunks(names))
    e_st = np.empty(0, dtype=np.int64)
    e_cols = (np.empty((0, 4)), np.empty((0, 9)))[:len(names) - 1]
    more = True
    for g_st, g_q in result.truth.chunks():
        s = 0
        while s < len(g_st):
            # Truth rows below the last estimate stamp at hand have all their estimates here.
            end = len(g_st) if not more else \
                int(np.searchsorted(g_st, e_st[-1])) if len(e_st) else 0
            if end > s:
                yield _match(g_st[s:end], g_q[s:end], e_st, e_cols, last)
                s = end
            if s < len(g_st) and more:
                nxt = next(chunks, None)
                if nxt is None:
                    more = False
                    continue
                n_st, n_cols = nxt[0], nxt[1:]
                if np.any(n_st[1:] < n_st[:-1]) or (len(e_st) and n_st[0] < e_st[-1]):
                    raise ValueError('cannot score estimates whose stamps decrease')
                keep = int(np.searchsorted(e_st, e_st[-1])) if len(e_st) else 0
                e_st = np.concatenate((e_st[keep:], n_st))  # the last stamp's run goes on
                e_cols = tuple(np.concatenate((c[keep:], n)) for c, n in zip(e_cols, n_cols))


def score(result):
    """Return the attitude scores of a replay against its ground truth (dict of floats).

    Ground-truth samples are matched to the estimate of exactly their stamp. The sums are
    taken over blocks of ``SCORE_ROWS`` matched samples (memory does not grow with the bag;
    the same floats for a streamed and a loaded result).
    """
    out = {'gt_samples': result.truth.n, 'matched': 0, 'missing': 0}
    first = next(result.estimates.chunks(('stamps_ns',)), [np.zeros(1, dtype=np.int64)])[0]
    t_origin = int(first[0])
    thr = CONVERGENCE_THRESHOLD_DEG

    def pairs():
        for _, q_true, ok, e_st, e_q, e_cov in _truth_matches(result, with_cov=True):
            out['missing'] += int(np.count_nonzero(~ok))
            yield e_st, e_q, e_cov, q_true[ok]

    n = 0
    sq = np.zeros(3)  # squared errors in deg^2: total, inclination, heading
    note = np.zeros(4)  # the note's squared component errors, from the second sample on
    worst = -math.inf
    t_first = t_after = None
    above_seen = False
    nees = {}
    for e_st, q_est, e_cov, q_true in reblock(pairs(), SCORE_ROWS):
        t_s = (e_st - t_origin) * 1e-9
        warm = t_s >= NEES_WARMUP_S
        e = metrics.error_quaternion(q_est, q_true)
        if np.any(warm):
            metrics.add_nees_sums(nees, metrics.nees_sums(
                metrics.rotation_vector_world(e[warm]), e_cov[warm].reshape(-1, 3, 3)))
        err = metrics.error_angles(e)
        ang = np.degrees(err.total)
        sq += [np.sum(np.square(ang)), np.sum(np.square(np.degrees(err.inclination))),
               np.sum(np.square(np.degrees(err.heading)))]
        worst = np.max([worst, np.max(ang)])  # nan stays nan
        d = (q_est - q_true) ** 2
        note += np.sum(d[1:] if n == 0 else d, axis=0)
        # Convergence: the time of the first sample after the last one above the threshold.
        above = np.flatnonzero(~(ang <= thr))
        if len(above):
            above_seen = True
            i = int(above[-1]) + 1
            t_after = t_s[i] if i < len(t_s) else None
        elif above_seen and t_after is None:
            t_after = t_s[0]
        if n == 0:
            t_first = t_s[0]
        n += len(ang)
    out['matched'] = n
    if n < 2:
        return out
    note /= n - 1
    conv = 0.0 if not above_seen else math.nan if t_after is None else float(t_after - t_first)
    out.update({
        'angle_rmse_deg': math.sqrt(sq[0] / n),
        'inclination_rmse_deg': math.sqrt(sq[1] / n),
        'heading_rmse_deg': math.sqrt(sq[2] / n),
        'max_error_deg': float(worst),
        'note_mse': [float(x) for x in note],
        'note_rmse': float(np.sqrt(np.mean(note))),
        'convergence_threshold_deg': thr,
        'convergence_time_s': _finite_or_none(conv),
        'nees_warmup_s': NEES_WARMUP_S,
        'nees': metrics.nees_summary(nees),
    })
    return out


def broad_score(result, sidecar):
    """Return BROAD's scores of a replay: total (9D with use_mag, else heading-aligned 6D).

    Also gives the inclination-only score. Computed over blocks of ``SCORE_ROWS`` scored
    samples (``metrics.broad_rmse_batches``): one pass over the result, two for 6D.
    """
    intervals = metrics.load_broad_intervals(sidecar)
    mode = '9d' if result.filter_settings.use_mag else '6d'
    missing = []

    def scored():
        n_missing = 0
        for stamps, q_true, ok, _, e_q in _truth_matches(result, last=True):
            inside = metrics.in_intervals(stamps, intervals)
            n_missing += int(np.count_nonzero(inside & ~ok))
            sel = inside[ok]
            yield e_q[sel], q_true[ok][sel]
        missing.append(n_missing)

    total, incl = metrics.broad_rmse_batches(lambda: reblock(scored(), SCORE_ROWS),
                                             (mode, 'inclination'))
    return {'mode': mode.upper(), 'rmse_deg': total.rmse_deg,
            'inclination_rmse_deg': incl.rmse_deg, 'scored': total.n_scored,
            'missing': missing[0], 'heading_offset_deg': total.heading_offset_deg,
            'sidecar': str(sidecar)}


def _finite_or_none(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def settings_dict(fs, ns):
    """Return the filter and node settings as one flat ``{name: value}``."""
    d = fs.as_dict()
    d.update(ns.as_dict())
    return d


# --- command line ---------------------------------------------------------------------------

def add_settings_arguments(parser):
    """Add ``--params-file`` and ``-p NAME:=VALUE`` (shared with compare and tune)."""
    parser.add_argument('--params-file', action='append', default=[], metavar='YAML',
                        help='ROS 2 parameter file (node keys as rcl reads them: /**, '
                             '/**/attitude_estimator, /ns/attitude_estimator, ...; the output '
                             'of ros2 param dump); may be given more than once')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        dest='params', help='override one parameter, typed like --ros-args -p')
    parser.add_argument('--node-name', default=DEFAULT_NODE_NAME,
                        help='node name whose parameter file entries apply (default '
                             f'{DEFAULT_NODE_NAME})')
    parser.add_argument('--namespace', default='/',
                        help='namespace of that node, as the node would run in it (default /)')


def parameter_scope(args):
    """Return ``(node_name, namespace)`` of parsed ``add_settings_arguments`` arguments."""
    return (getattr(args, 'node_name', DEFAULT_NODE_NAME), getattr(args, 'namespace', '/'))


def add_topic_arguments(parser):
    """Add ``--imu-topic``, ``--mag-topic`` and ``--gt-topic``."""
    parser.add_argument('--imu-topic', default=IMU_TOPIC, help='sensor_msgs/Imu input topic')
    parser.add_argument('--mag-topic', default=MAG_TOPIC,
                        help='sensor_msgs/MagneticField input topic (optional in the bag)')
    parser.add_argument('--gt-topic', default=GT_TOPIC,
                        help='geometry_msgs/PoseStamped ground truth (optional in the bag)')


def add_arguments(parser):
    """Add the ``estimator replay`` arguments to ``parser``."""
    parser.add_argument('input_bag', metavar='INPUT_BAG', help='rosbag2 bag (MCAP or sqlite3)')
    parser.add_argument('--output', '-o', metavar='OUTPUT_BAG',
                        help='write the estimates to this MCAP bag (must not exist)')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace OUTPUT_BAG when it exists')
    add_settings_arguments(parser)
    add_topic_arguments(parser)
    parser.add_argument('--plot', metavar='PNG', help='save a plot of the replay')
    parser.add_argument('--broad-sidecar', metavar='JSON',
                        help='BROAD sidecar with the movement intervals (default: '
                             '<INPUT_BAG>.broad.json when present)')
    parser.add_argument('--json', action='store_true',
                        help='print one JSON object with the results as the last line')


def error(prog, message):
    """Print ``<prog>: error: <message>`` on one line to stderr; return exit code 2."""
    print(f'{prog}: error: {" ".join(str(message).split())}', file=sys.stderr)
    return 2


def summary_dict(result, input_bag=None, output=None):
    """Return the JSON summary of a replay: counts, scores, timing and the settings used."""
    return {
        'input': None if input_bag is None else str(input_bag),
        'output': None if output is None else str(output),
        'imu_messages': result.imu_count,
        'mag_messages': result.mag_count,
        'estimates': result.n_estimates,
        'rejected': result.counters,
        'cpu_per_step_ms': result.cpu_per_step_s * 1e3,
        'metrics': result.metrics,
        'broad': result.broad,
        'settings': settings_dict(result.filter_settings, result.node_settings),
    }


def format_report(result):
    """Return the human-readable report of a replay (lines of text)."""
    lines = [f'estimates: {result.n_estimates} of {result.imu_count} IMU messages, '
             f'{result.mag_count} magnetometer messages']
    if result.counters:
        lines.append('rejected: ' + ', '.join(f'{k} {v}' for k, v in
                                              sorted(result.counters.items())))
    m = result.metrics
    if m.get('matched'):
        lines.append(f'ground truth: {m["matched"]} samples matched, {m["missing"]} without '
                     'an estimate')
        lines.append(f'attitude error RMSE {m["angle_rmse_deg"]:.3f} deg (inclination '
                     f'{m["inclination_rmse_deg"]:.3f}, heading {m["heading_rmse_deg"]:.3f}), '
                     f'max {m["max_error_deg"]:.3f} deg')
        lines.append(metrics.format_note_line('estimator', m['note_mse'], m['note_rmse']))
        conv = m['convergence_time_s']
        thr = m['convergence_threshold_deg']
        lines.append(f'convergence time (error stays below {thr:g} deg): '
                     + ('not converged' if conv is None else f'{conv:.2f} s'))
        lines.extend(format_nees(m))
    elif result.truth is None:
        lines.append('no ground truth in the bag: no scores')
    b = result.broad
    if b:
        lines.append(f'BROAD {b["mode"]} RMSE {b["rmse_deg"]:.3f} deg (inclination '
                     f'{b["inclination_rmse_deg"]:.3f}) over {b["scored"]} scored samples, '
                     f'{b["missing"]} missing')
    lines.append(f'cpu per step: {result.cpu_per_step_s * 1e3:.4f} ms')
    return lines


def _fmt(value, spec):
    return '-' if value is None else format(value, spec)


def format_nees(m):
    """Return the report lines of the honesty scores in ``metrics`` dict ``m`` (none: [])."""
    parts = m.get('nees') or {}
    if not any(v['samples'] for v in parts.values()):
        return []
    lines = [f'covariance honesty after {m["nees_warmup_s"]:g} s (NEES against the published '
             'orientation covariance; consistent: mean = dof, 95 % in the band, trace ratio 1):']
    for name, v in parts.items():
        band = None if v['inside_band'] is None else 100.0 * v['inside_band']
        lines.append(f'  {name}: mean NEES {_fmt(v["mean_nees"], ".2f")} (dof {v["dof"]}), '
                     f'{_fmt(band, ".1f")} % inside the 95 % band, trace ratio '
                     f'(empirical / published) {_fmt(v["trace_ratio"], ".2f")}')
    return lines


def settings_for_bag(bag, params_files=(), overrides=(), node_name=DEFAULT_NODE_NAME,
                     namespace='/'):
    """Return ``(FilterSettings, NodeSettings, note)`` for replaying ``bag``.

    The world frame is the parameters' when a file or override sets ``world_frame``; else the
    one the bag's metadata declares (``bag.bag_world_frame``); else the default (ENU).

    :param bag: the input bag folder.
    :param params_files: parameter files (``--params-file``), in order.
    :param overrides: ``name:=value`` strings (``-p``).
    :param node_name: the node whose parameter file entries apply.
    :param namespace: that node's namespace.
    :returns: the settings and a line saying which world frame is used and why.
    :raises ValueError: on bad parameters or an unreadable bag.
    """
    params = merge_parameters(params_files, overrides, node_name, namespace)
    declared = bagio.bag_world_frame(bag)
    if 'world_frame' in params:
        source = 'from the parameters'
        if declared is not None and declared != params['world_frame']:
            source += f'; the bag declares {declared}'
    elif declared is not None:
        params['world_frame'] = declared
        source = "from the bag's metadata"
    else:
        source = 'the default; the bag declares none'
    fs, ns = settings_from_parameters(params)
    return fs, ns, f'world frame: {fs.world_frame} ({source})'


def check_output_folder(path, option):
    """Raise ValueError unless the folder ``path`` would be written in is a writable folder.

    :param path: the file or bag folder to write.
    :param option: the command line option that named it, for the message.
    """
    folder = Path(path).absolute().parent
    for p in [folder] + list(folder.parents):
        if p.exists():
            if not p.is_dir():
                raise ValueError(f'{option} {path}: {p} is a file, not a folder')
            break
    if not folder.is_dir():
        raise ValueError(f'{option} {path}: the folder {folder} does not exist')
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f'{option} {path}: the folder {folder} is not writable')


def plot_module():
    """Return :mod:`estimator.plot` with matplotlib, or raise ValueError saying what is missing."""
    try:
        from estimator import plot
        plot.require_matplotlib()
    except ImportError as err:
        from estimator.cli import missing_dependency
        raise ValueError(f'--plot {missing_dependency(err)}') from None
    return plot


def run(args):
    """Run ``estimator replay``; return the exit code."""
    prog = 'estimator replay'
    try:
        input_bag = Path(args.input_bag)
        fs, ns, frame_note = settings_for_bag(input_bag, args.params_file, args.params,
                                              *parameter_scope(args))
        print(frame_note, flush=True)
        sidecar = args.broad_sidecar
        if sidecar is not None and not Path(sidecar).is_file():
            raise ValueError(f'BROAD sidecar {sidecar} does not exist')
        if sidecar is None:
            sidecar = sidecar_path(input_bag)
        if args.output is not None:
            out = Path(args.output)
            if out.exists() and not args.overwrite:
                raise ValueError(f'output {out} exists already (use --overwrite)')
            check_output_folder(out, '--output')
            interrupt.remove_stale_partials(out, prog)
        plot = None
        if args.plot:  # before the replay: a plot that cannot be written leaves no bag
            plot = plot_module()
            check_output_folder(Path(args.plot), '--plot')
        result = replay_bag(input_bag, args.output, fs, ns, imu_topic=args.imu_topic,
                            mag_topic=args.mag_topic, gt_topic=args.gt_topic,
                            sidecar=sidecar, progress=sys.stderr.isatty(),
                            overwrite=args.overwrite)
    except ValueError as err:  # BagError is a ValueError
        return error(prog, err)
    try:
        for line in format_report(result):
            print(line)
        if plot is not None:  # the only part that loads the result's arrays
            try:
                plot.plot_replay(result, args.plot, title=input_bag.name)
            except (OSError, ValueError) as err:
                if args.output:  # a failed replay leaves nothing under the output name
                    shutil.rmtree(args.output, ignore_errors=True)
                return error(prog, f'cannot write the plot {args.plot}: {err}')
            print(f'plot: {args.plot}')
        if args.output:
            print(f'output: {args.output}')
        if args.json:
            print(json.dumps(summary_dict(result, input_bag, args.output)))
    finally:
        result.close()
    return 0
