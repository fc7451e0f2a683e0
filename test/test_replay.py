"""Tests of ``estimator replay`` and ``estimator compare`` (CLI and Python API)."""

import contextlib
import gc
import io
import json
from pathlib import Path
import shutil

from conftest import BAGS_DIR, CONFIG_DIR
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from reference_steps import ReferenceSteps
from scoring_reference import assert_scores_close, reference_broad, reference_score, \
    reference_scores

from estimator import bag as bagio
from estimator import metrics
from estimator import replay
from estimator import simulate
from estimator import spill
from estimator.cli import main
from estimator.filter.kernel import Events, KernelFilter
from estimator.mounting import world_frame_id
from estimator.params import load_settings
from estimator.replay import replay_bag
from estimator.settings import FilterSettings

SEED_DURATION = 30.0
AUV_DURATION = 20.0


def _cli(argv):
    """Run ``estimator`` in-process; return (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Write short seed (NWU, mag on IMU stamps) and AUV (NED, 25 Hz mag) scenario bags."""
    d = tmp_path_factory.mktemp('replay_bags')
    seed = simulate.seed_scenario(seed=1, duration=SEED_DURATION)
    auv = simulate.auv_scenario(seed=2, duration=AUV_DURATION)
    simulate.write_scenario_bag(seed, d / 'seed')
    simulate.write_scenario_bag(auv, d / 'auv_sqlite', storage='sqlite3')
    return {'dir': d, 'seed': (d / 'seed', seed), 'auv': (d / 'auv_sqlite', auv)}


def _settings_for(sc, **extra):
    """Return the FilterSettings of a scenario's world frame and noise."""
    accel_noise = 0.3 if sc.name == 'auv' else 0.05  # the AUV surges and heaves
    return FilterSettings(world_frame=sc.world_frame, accel_noise=accel_noise, mag_noise=2e-6,
                          **extra)


def _direct_filter(sc, fs, limit=None):
    """Run the filter by hand on a scenario's arrays: the sequence the core documents.

    The first ``limit`` IMU samples (default all) with the numpy reference's filter steps
    (``reference_steps``, no input rules), then the rest with the kernel from that state.
    """
    ekf = ReferenceSteps(fs)
    events = [(int(t), 0, k) for k, t in enumerate(sc.stamps_ns)]
    events += [(int(t), 1, k) for k, t in enumerate(sc.mag_stamps_ns)]
    events.sort()
    qs, last, pending = [], None, None
    for e, (t, kind, k) in enumerate(events):
        if limit is not None and len(qs) == limit:
            return np.concatenate([np.array(qs), _kernel_from(ekf, last, sc, events[e:])])
        if kind == 1:
            if ekf.initialized:
                ekf.update_mag(sc.mag[k])
            else:
                pending = sc.mag[k]
            continue
        if not ekf.initialized:
            ekf.initialize(sc.accel[k], pending)
        else:
            ekf.predict(sc.gyro[k], (t - last) * 1e-9)
            ekf.update_accel(sc.accel[k])
        last = t
        qs.append(ekf.q)
    return np.array(qs)


def _kernel_from(steps, last, sc, events):
    """Run ``events`` (``(t, kind, k)``) through the kernel from the filter state of ``steps``.

    :param last: the stamp of the last IMU sample ``steps`` was given, ns.
    """
    kf = KernelFilter([steps.settings])
    kf.state.f[0], kf.state.i[0] = steps.state.f[0], steps.state.i[0]
    kf.state.last_imu_ns, kf.state.has_last_imu = last, 1
    values = np.zeros((len(events), 6))
    for j, (t, kind, k) in enumerate(events):
        values[j] = np.r_[sc.gyro[k], sc.accel[k]] if kind == 0 else np.r_[sc.mag[k], 0, 0, 0]
    ev = Events.from_arrays([kind for _, kind, _ in events], [t for t, _, _ in events], values)
    return kf.run(ev, record='imu', record_mode='q').record[:, 0]


def _params_file(tmp_path, fs):
    lines = ['/**:', '  ros__parameters:']
    for k, v in fs.as_dict().items():
        lines.append(f'    {k}: {json.dumps(v)}')
    p = tmp_path / 'params.yaml'
    p.write_text('\n'.join(lines) + '\n')
    return p


def _read_rosbags(path):
    out = {}
    for topic, log_ns, msg in bagio.iter_messages(path):
        out.setdefault(topic, []).append((log_ns, msg))
    return out


@pytest.mark.parametrize('which', ['seed', 'auv'])
def test_cli_replay_reproduces_the_filter_and_writes_a_readable_bag(bags, tmp_path, which):
    path, sc = bags[which]
    fs = _settings_for(sc)
    before = sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in path.iterdir())
    out = tmp_path / 'out'
    code, stdout, stderr = _cli(['replay', path, '--output', out, '--json',
                                 '--params-file', _params_file(tmp_path, fs),
                                 '-p', 'diagnostics_period:=0.5'])
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    n = len(sc.stamps_ns)
    assert summary['estimates'] == n and summary['imu_messages'] == n
    assert summary['settings']['world_frame'] == sc.world_frame
    assert summary['settings']['diagnostics_period'] == 0.5
    assert 'state MSE of estimator: [' in stdout
    # The input bag is untouched.
    after = sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in path.iterdir())
    assert before == after

    expected = _direct_filter(sc, fs, limit=300)
    msgs = _read_rosbags(out)
    assert set(msgs) == {'/attitude/pose', '/imu/data', '/diagnostics', '/tf'}
    pose = msgs['/attitude/pose']
    q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                   m.pose.orientation.w] for _, m in pose])
    # the filter run by hand to round-off (the reference's steps, then the kernel)
    np.testing.assert_allclose(q, expected, rtol=0, atol=1e-12)
    assert [bagio.stamp_to_ns(m.header.stamp) for _, m in pose] == list(sc.stamps_ns)
    assert [t for t, _ in pose] == list(sc.stamps_ns)
    assert {m.header.frame_id for _, m in pose} == {world_frame_id(sc.world_frame)}
    imu = msgs['/imu/data']
    assert len(imu) == n
    m0 = imu[-1][1]
    np.testing.assert_array_equal([m0.angular_velocity.x, m0.angular_velocity.y,
                                   m0.angular_velocity.z], sc.gyro[-1])
    assert m0.orientation.w == pytest.approx(expected[-1][3], rel=0, abs=1e-12)
    cov = np.asarray(m0.orientation_covariance).reshape(3, 3)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and m0.header.frame_id == 'imu_link'
    diags = msgs['/diagnostics']
    duration = (sc.stamps_ns[-1] - sc.stamps_ns[0]) * 1e-9
    assert len(diags) == int(duration / 0.5) + 1
    st = diags[-1][1].status[0]
    assert st.name == 'attitude_estimator: filter' and st.hardware_id == 'imu_link'
    keys = {kv.key for kv in st.values}
    assert {'covariance_trace', 'imu_rate_hz', 'attitude_sigma_z_deg'} <= keys

    # Sign-invariant error is small with the magnetometer.
    assert summary['metrics']['angle_rmse_deg'] < 3.0
    assert summary['metrics']['matched'] == n and summary['metrics']['missing'] == 0

    # The mcap reader with the ROS 2 decoder reads the same bag.
    mcap_file = next(out.glob('*.mcap'))
    with open(mcap_file, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        q2 = [(m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
               m.pose.orientation.w)
              for _, _, _, m in reader.iter_decoded_messages(topics=['/attitude/pose'])]
    np.testing.assert_array_equal(np.array(q2), q)  # the same bag, read another way


def test_python_api_matches_the_cli_and_writes_nothing_without_output(bags):
    path, sc = bags['seed']
    fs = _settings_for(sc)
    r = replay_bag(path, None, fs)
    np.testing.assert_allclose(r.q, _direct_filter(sc, fs, limit=300), rtol=0, atol=1e-12)
    assert r.sigma.shape == (len(sc.stamps_ns), 3) and np.all(r.sigma > 0)
    assert r.cpu_per_step_s > 0
    assert r.metrics['note_rmse'] > 0 and r.broad is None
    assert sorted(p.name for p in bags['dir'].iterdir()) == ['auv_sqlite', 'seed']


def test_compare_prints_the_four_settings(bags):
    path, sc = bags['seed']
    code, stdout, stderr = _cli(['compare', path, '-p', f'world_frame:={sc.world_frame}',
                                 '--json'])
    assert code == 0, stderr
    rows = json.loads(stdout.strip().splitlines()[-1])['rows']
    assert [r['setting'] for r in rows] == ['no flip, -[y_g x]', 'no flip, 0',
                                            'flip, -[y_g x]', 'flip, 0']
    # The sign flip changes the raw metric only, never the attitude (seed-notes section 4).
    assert rows[0]['angle_rmse_deg'] == pytest.approx(rows[2]['angle_rmse_deg'], rel=1e-9)
    assert rows[1]['angle_rmse_deg'] == pytest.approx(rows[3]['angle_rmse_deg'], rel=1e-9)
    assert '| setting | per-component MSE' in stdout


def test_plot_is_written(bags, tmp_path):
    path, sc = bags['auv']
    png = tmp_path / 'r.png'
    code, _, stderr = _cli(['replay', path, '--plot', png, '-p', 'world_frame:=ned',
                            '-p', 'accel_noise:=0.3'])
    assert code == 0, stderr
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 20_000


def _truncated_copy(src, dst):
    shutil.copytree(src, dst)
    f = next(dst.glob('*.mcap'))
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 2])
    return dst


def _corrupt_copy(src, dst):
    shutil.copytree(src, dst)
    f = next(dst.glob('*.mcap'))
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 4096] = bytes(4096)
    f.write_bytes(bytes(data))
    return dst


def _no_imu_bag(path):
    with bagio.BagWriter(path) as w:
        w.add_topic('/imu/mag', bagio.MAG)
        w.write('/imu/mag', 1, bagio.mag_msg(1, 'imu_link', [1e-5, 0, 0]))
    return path


@pytest.mark.parametrize('case', ['missing', 'no_imu', 'truncated', 'corrupt', 'unknown_param',
                                  'bad_value', 'bad_params_file', 'not_a_bag'])
def test_bad_input_exits_2_with_one_line_and_no_output(bags, tmp_path, case):
    seed_path = bags['seed'][0]
    src = seed_path
    argv_extra = []
    if case == 'missing':
        src = tmp_path / 'nope'
    elif case == 'no_imu':
        src = _no_imu_bag(tmp_path / 'noimu')
    elif case == 'truncated':
        src = _truncated_copy(seed_path, tmp_path / 'trunc')
    elif case == 'corrupt':
        src = _corrupt_copy(seed_path, tmp_path / 'corrupt')
    elif case == 'unknown_param':
        argv_extra = ['-p', 'gyro_nosie:=1.0']
    elif case == 'bad_value':
        argv_extra = ['-p', 'world_frame:=xyz']
    elif case == 'bad_params_file':
        argv_extra = ['--params-file', tmp_path / 'absent.yaml']
    elif case == 'not_a_bag':
        src = tmp_path / 'empty'
        src.mkdir()
    out = tmp_path / 'out'
    code, stdout, stderr = _cli(['replay', src, '--output', out, *argv_extra])
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('estimator replay: error: '), stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith('.out')] == []
    expect = {'missing': 'does not exist', 'no_imu': 'no IMU topic',
              'unknown_param': "'gyro_noise'", 'bad_value': 'enu, ned, nwu',
              'bad_params_file': 'cannot read parameter file'}
    if case in expect:
        assert expect[case] in lines[0]
    code, _, stderr = _cli(['compare', src, *argv_extra])
    assert code == 2 and stderr.startswith('estimator compare: error: ')


def test_existing_output_is_not_overwritten(bags, tmp_path):
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'keep').write_text('x')
    code, _, stderr = _cli(['replay', bags['seed'][0], '--output', out])
    assert code == 2 and 'exists' in stderr
    assert (out / 'keep').read_text() == 'x'


def test_cli_topic_options_and_overwrite(bags, tmp_path):
    """Replay a bag with its topics renamed (decoys on the default names) and overwrite."""
    path, sc = bags['auv']
    renamed = {replay.IMU_TOPIC: '/sensors/imu', replay.MAG_TOPIC: '/sensors/mag',
               replay.GT_TOPIC: '/truth/pose'}
    src = tmp_path / 'renamed'
    with bagio.open_reader(path) as reader, bagio.BagWriter(src) as w:
        conns = [c for c in reader.connections if c.topic in renamed]
        for c in conns:
            w.add_topic(renamed[c.topic], c.msgtype)
            w.add_topic(c.topic, c.msgtype)  # a decoy: the first 40 messages only
        count = {}
        for conn, t, raw in reader.messages(connections=conns):
            w.write(renamed[conn.topic], t, bytes(raw))
            count[conn.topic] = count.get(conn.topic, 0) + 1
            if count[conn.topic] <= 40:
                w.write(conn.topic, t, bytes(raw))
    settings = ['-p', 'world_frame:=ned', '-p', 'accel_noise:=0.3']
    out = tmp_path / 'out'
    code, stdout, stderr = _cli(['replay', src, '--imu-topic', '/sensors/imu',
                                 '--mag-topic', '/sensors/mag', '--gt-topic', '/truth/pose',
                                 '--output', out, '--json', *settings])
    assert code == 0, stderr
    got = json.loads(stdout.strip().splitlines()[-1])
    code, stdout, stderr = _cli(['replay', path, '--json', *settings])
    assert code == 0, stderr
    ref = json.loads(stdout.strip().splitlines()[-1])
    n = len(sc.stamps_ns)
    assert (got['estimates'], got['mag_messages']) == (n, len(sc.mag_stamps_ns))
    assert got['metrics']['matched'] == n
    for key in ('estimates', 'imu_messages', 'mag_messages', 'rejected', 'metrics'):
        assert got[key] == ref[key], key
    first = bagio.read_topic_arrays(out, ['/attitude/pose'])['/attitude/pose']['q']

    # --overwrite replaces the output bag (here with other settings: other estimates).
    code, _, stderr = _cli(['replay', src, '--imu-topic', '/sensors/imu',
                            '--mag-topic', '/sensors/mag', '--output', out, '--overwrite',
                            '-p', 'world_frame:=ned', '-p', 'accel_noise:=2.0'])
    assert code == 0, stderr
    second = bagio.read_topic_arrays(out, ['/attitude/pose'])['/attitude/pose']['q']
    assert len(second) == n and np.abs(second - first).max() > 1e-3
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out', 'renamed']


def test_subprocess_cli_json_last_line(bags, tmp_path):
    import subprocess
    import sys
    path, sc = bags['auv']
    proc = subprocess.run([sys.executable, '-m', 'estimator.cli', 'replay', str(path),
                           '-p', 'world_frame:=ned', '--json'],
                          capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ''  # no progress bar when stderr is not a TTY
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary['estimates'] == len(sc.stamps_ns)


BUNDLED = {
    'seed_reference': ('seed_reference.yaml', [], 1.0),
    'seed_substeps': ('estimator.yaml', ['world_frame:=nwu'], 1.0),
    'auv_waves': ('estimator.yaml', ['world_frame:=ned', 'accel_noise:=0.3'], 2.0),
}


@pytest.mark.parametrize('name', sorted(BUNDLED))
def test_bundled_bags_replay_through_the_cli(name, tmp_path):
    path = BAGS_DIR / name
    if not (path / 'metadata.yaml').exists():
        pytest.skip(f'bundled bag {name} is not in bags/ (run estimator simulate)')
    config, overrides, bound_deg = BUNDLED[name]
    argv = ['replay', path, '--output', tmp_path / 'out', '--json',
            '--params-file', CONFIG_DIR / config]
    for o in overrides:
        argv += ['-p', o]
    code, stdout, stderr = _cli(argv)
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    info = bagio.bag_info(path)
    n = info['topics']['/imu/data_raw'][1]
    assert summary['estimates'] == n
    out = bagio.read_topic_arrays(tmp_path / 'out', ['/attitude/pose'])['/attitude/pose']
    truth = bagio.read_topic_arrays(path, ['/ground_truth/pose'])['/ground_truth/pose']
    np.testing.assert_array_equal(out['stamps_ns'], truth['stamps_ns'])
    err = metrics.angle_errors(out['q'], truth['q'])
    rmse = float(np.degrees(np.sqrt(np.mean(err.total ** 2))))
    assert rmse == pytest.approx(summary['metrics']['angle_rmse_deg'], rel=1e-9)
    assert summary['metrics']['missing'] == 0
    assert rmse < bound_deg


# --- streamed results and scores: bounded memory, the same numbers -------------------------

def _copy_bag(src, dst, seconds, drop_imu_every=0, late_truth_every=0, late_ns=0):
    """Copy the first ``seconds`` of ``src``; drop every n-th IMU message, log truth late."""
    with bagio.open_reader(src) as reader, bagio.BagWriter(dst) as w:
        for conn in reader.connections:
            w.add_topic(conn.topic, conn.msgtype)
        n_imu = n_gt = 0
        for conn, t, raw in reader.messages(stop=reader.start_time + int(seconds * 1e9)):
            if conn.topic == replay.IMU_TOPIC:
                n_imu += 1
                if drop_imu_every and n_imu % drop_imu_every == 0:
                    continue
            elif conn.topic == replay.GT_TOPIC:
                n_gt += 1
                if late_truth_every and n_gt % late_truth_every == 0:
                    t += late_ns
            w.write(conn.topic, t, raw)
    return dst


def _sidecar(path, bag):
    """Write a BROAD sidecar for ``bag``: two movement intervals with edges on truth stamps."""
    gt = bagio.read_topic_arrays(bag, [replay.GT_TOPIC])[replay.GT_TOPIC]['stamps_ns']
    gt = np.sort(gt)
    n = len(gt)
    edges = [(gt[n // 20], gt[n // 2]), (gt[n // 2 + 37] + 1, gt[n - 30])]
    path.write_text(json.dumps({'movement_intervals': [
        {'start_stamp_ns': int(a), 'end_stamp_ns': int(b)} for a, b in edges]}))
    return path


def _refuse_loading(self):
    raise AssertionError('a result table was loaded whole')


def _settings(name, use_mag):
    config, overrides, _ = BUNDLED[name]
    return load_settings([CONFIG_DIR / config],
                         overrides + [f'use_mag:={"true" if use_mag else "false"}'])


@pytest.mark.parametrize('use_mag', [True, False], ids=['9D', '6D'])
@pytest.mark.parametrize('name', sorted(BUNDLED))
def test_streamed_scores_equal_the_whole_array_computation(name, use_mag, tmp_path,
                                                           monkeypatch):
    """Scores over spilled chunks (BROAD 9D and 6D too) = metrics over whole arrays, to 1e-9."""
    path = BAGS_DIR / name
    if not (path / 'metadata.yaml').exists():
        pytest.skip(f'bundled bag {name} is not in bags/ (run estimator simulate)')
    fs, ns = _settings(name, use_mag)
    sidecar = _sidecar(tmp_path / 'trial.broad.json', path)
    monkeypatch.setattr(replay, 'RECORD_ROWS', 1000)
    monkeypatch.setattr(replay, 'SCORE_ROWS', 777)
    with monkeypatch.context() as m:
        m.setattr(spill.Table, 'arrays', _refuse_loading)
        r = replay.run_stream(path, fs, ns, sidecar=sidecar)
    assert not r.estimates.in_memory and not r.truth.in_memory  # chunks in the spill file
    want_metrics, want_broad = reference_scores(r, sidecar)
    assert r.estimates.in_memory and r.truth.in_memory  # loaded by reading the arrays
    assert len(r.stamps_ns) == r.n_estimates == r.metrics['matched'] > 9000
    assert_scores_close(r.metrics, want_metrics)
    assert_scores_close(r.broad, want_broad)
    assert r.broad['mode'] == ('9D' if use_mag else '6D') and r.broad['scored'] > 8000
    assert (r.broad['heading_offset_deg'] != 0.0) == (not use_mag)
    r.close()


@pytest.mark.parametrize('case', ['imu_gaps', 'late_truth'])
def test_streamed_scores_of_gaps_and_late_truth_equal_the_sorted_replay(case, tmp_path,
                                                                        monkeypatch):
    """Missing estimates, truth logged past the reorder window: same as the full sort."""
    src = _copy_bag(BAGS_DIR / 'auv_waves', tmp_path / case, 40.0,
                    drop_imu_every=37 if case == 'imu_gaps' else 0,
                    late_truth_every=53 if case == 'late_truth' else 0,
                    late_ns=3 * replay.REORDER_WINDOW_NS)
    fs, ns = _settings('auv_waves', False)
    sidecar = _sidecar(tmp_path / 'trial.broad.json', src)
    monkeypatch.setattr(replay, 'RECORD_ROWS', 512)
    ref = replay_bag(src, None, fs, ns, sidecar=sidecar, stream=False)
    got = replay.run_stream(src, fs, ns, sidecar=sidecar)
    assert got.truth.in_memory == (case == 'late_truth')  # sorted in memory, or streamed
    assert got.metrics == ref.metrics and got.broad == ref.broad  # the same blocks, floats
    np.testing.assert_array_equal(got.gt_stamps_ns, ref.gt_stamps_ns)
    np.testing.assert_array_equal(got.gt_q, ref.gt_q)
    want_metrics, want_broad = reference_scores(got, sidecar)
    assert_scores_close(got.metrics, want_metrics)
    assert_scores_close(got.broad, want_broad)
    if case == 'imu_gaps':
        assert got.metrics['missing'] > 50 and got.broad['missing'] > 50


def test_cli_replay_reports_the_scores_without_loading_the_arrays(tmp_path, monkeypatch):
    """The default command line keeps no result array; --plot loads them."""
    path = BAGS_DIR / 'auv_waves'
    if not (path / 'metadata.yaml').exists():
        pytest.skip('bundled bag auv_waves is not in bags/')
    sidecar = _sidecar(tmp_path / 'trial.broad.json', path)
    monkeypatch.setattr(replay, 'RECORD_ROWS', 2000)
    spills = []

    class Recorded(spill.Spill):
        def __init__(self):
            super().__init__()
            spills.append(self)
    monkeypatch.setattr(replay, 'Spill', Recorded)
    argv = ['replay', path, '--json', '--broad-sidecar', sidecar, '-p', 'world_frame:=ned',
            '-p', 'accel_noise:=0.3', '--output', tmp_path / 'out']
    with monkeypatch.context() as m:
        m.setattr(spill.Table, 'arrays', _refuse_loading)
        code, stdout, stderr = _cli(argv)
    assert code == 0, stderr
    assert len(spills) == 1 and spills[0].closed
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert f'BROAD 9D RMSE {summary["broad"]["rmse_deg"]:.3f} deg' in stdout
    r = replay_bag(path, None, *load_settings([], ['world_frame:=ned', 'accel_noise:=0.3']),
                   sidecar=sidecar)
    want_metrics, want_broad = reference_scores(r, sidecar)
    assert_scores_close(summary['metrics'], want_metrics)
    assert_scores_close(summary['broad'], want_broad)
    assert summary['estimates'] == len(r.stamps_ns) == 12000


def test_streamed_replay_closes_its_temporary_file_on_every_exit(tmp_path, monkeypatch):
    files = []

    class Recorded(spill.Spill):
        def __init__(self):
            super().__init__()
            files.append(self._f)
    monkeypatch.setattr(replay, 'Spill', Recorded)
    src = _copy_bag(BAGS_DIR / 'seed_reference', tmp_path / 'short', 6.0)
    r = replay.run_stream(src)
    assert len(files) == 1 and not files[0].closed
    del r
    gc.collect()
    assert files[0].closed  # gone with its result
    r = replay.run_stream(src)
    r.close()
    assert files[1].closed
    with pytest.raises(ValueError, match='spill file is closed'):
        r.q
    bad = tmp_path / 'bad.broad.json'
    bad.write_text('{"movement_intervals": []}')
    with pytest.raises(ValueError, match='movement_intervals'):
        replay.run_stream(src, sidecar=bad)  # fails when scoring, after the replay
    with pytest.raises(ValueError, match='must not be the input'):
        replay.run_stream(src, output=src)
    lagged = tmp_path / 'lagged'
    with bagio.open_reader(BAGS_DIR / 'seed_reference') as reader, bagio.BagWriter(lagged) as w:
        for conn in reader.connections:
            w.add_topic(conn.topic, conn.msgtype)
        for k, (conn, t, raw) in enumerate(reader.messages(stop=reader.start_time + 30 * 10**9)):
            late = conn.topic == replay.IMU_TOPIC and k % 101 == 0
            w.write(conn.topic, t + (3 * replay.REORDER_WINDOW_NS if late else 0), raw)
    monkeypatch.setattr(replay, 'CHUNK_SIZE', 1024)  # batches shorter than the 30-s bag
    with pytest.raises(replay._OutOfOrder):  # the stamps lag more than the reorder window
        replay.run_stream(lagged)
    assert len(files) == 5 and all(f.closed for f in files)


def _hand_result(stamps, gt_stamps, chunk, seed=3):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(len(stamps), 4))
    gt_q = rng.normal(size=(len(gt_stamps), 4))
    zeros = [np.zeros((len(stamps),) + shape) for _, _, shape in replay.ESTIMATE_COLUMNS[2:]]
    est = spill.Table.from_arrays(replay.ESTIMATE_COLUMNS, [stamps, q] + zeros, chunk)
    truth = spill.Table.from_arrays(replay.TRUTH_COLUMNS, [gt_stamps, gt_q], chunk)
    return replay.ReplayResult(estimates=est, counters={}, imu_count=len(stamps), mag_count=0,
                               cpu_s=0.0, filter_settings=FilterSettings(use_mag=False),
                               node_settings=None, truth=truth)


@pytest.mark.parametrize('chunk', [1, 3, 4, 1000])
def test_repeated_estimate_stamps_match_first_for_score_and_last_for_broad(
        chunk, tmp_path, monkeypatch):
    """Runs of one stamp across chunk edges: the whole-array rules (first / last estimate)."""
    monkeypatch.setattr(replay, 'SCORE_ROWS', 5)
    stamps = np.array([2, 3, 3, 3, 4, 6, 6, 7, 9, 9, 9, 9, 10, 12, 13, 13], dtype=np.int64)
    gt_stamps = np.array([1, 2, 3, 3, 5, 6, 7, 8, 9, 9, 11, 12, 13, 14, 15], dtype=np.int64)
    r = _hand_result(stamps, gt_stamps, chunk)
    sidecar = tmp_path / 's.broad.json'
    sidecar.write_text(json.dumps({'movement_intervals': [
        {'start_stamp_ns': 2, 'end_stamp_ns': 10}, {'start_stamp_ns': 12,
                                                    'end_stamp_ns': 20}]}))
    assert_scores_close(replay.score(r), reference_score(stamps, r.q, gt_stamps, r.gt_q))
    got = replay.broad_score(r, sidecar)
    assert_scores_close(got, reference_broad(stamps, r.q, gt_stamps, r.gt_q,
                                             metrics.load_broad_intervals(sidecar), False,
                                             sidecar))
    assert got['missing'] == 4  # 5, 8, 14, 15 have no estimate
    with pytest.raises(ValueError, match='decrease'):
        replay.score(_hand_result(np.array([1, 2, 5, 4, 6], dtype=np.int64), gt_stamps, 2))


# Measured: 2.3 MiB (the result rows fill their first chunk); keeping the raw bytes of every
# message read makes it 8.2 MiB.
REPLAY_RSS_GROWTH_KIB = 5120


def test_streamed_replay_memory_stays_flat(monkeypatch):
    """Record the RSS at each chunk the replay reads from the bundled 120 s bag: it is flat.

    The streamed replay keeps its rows in a temporary file, so after its first chunks its
    memory does not grow with the bag (the reliability soak in ``benchmarks/`` is the long
    version). The RSS is read where the replay reads the bag (``replay._raw_batches``), so
    the samples follow the messages read, whatever the machine's load.
    """
    status = Path('/proc/self/status')
    path = BAGS_DIR / 'auv_waves'
    if not status.exists() or not (path / 'metadata.yaml').exists():
        pytest.skip('needs Linux /proc and bags/auv_waves')

    def rss_kib():
        for line in status.read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])

    samples = []  # (messages read, RSS in KiB)
    batches = replay._raw_batches

    def recording(*args, **kwargs):
        n = 0
        for last_log, m, groups in batches(*args, **kwargs):
            n += m
            samples.append((n, rss_kib()))
            yield last_log, m, groups

    monkeypatch.setattr(replay, '_raw_batches', recording)
    monkeypatch.setattr(replay, 'CHUNK_SIZE', 1024)
    fs, ns = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    result = replay_bag(path, filter_settings=fs, node_settings=ns, sidecar=None)
    assert result.n_estimates == 12000
    result.close()
    total = samples[-1][0]
    first = [r for n, r in samples if n <= total / 3]
    last = [r for n, r in samples if n > 2 * total / 3]
    assert total == 27000 and len(first) > 5 and len(last) > 5
    print(f'replay RSS: {first[-1]} KiB after a third of the messages, at most {max(last)} KiB '
          'in the last third')
    assert max(last) - first[-1] < REPLAY_RSS_GROWTH_KIB, (first[-1], max(last))
