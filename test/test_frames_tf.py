"""Frames, mounting, /tf and diagnostics names in the replay's output bag and the node.

A 10-s slice of the bundled NED bag is replayed with and without a mounting (streamed and
full-sort), and the node (in this process, its publishers captured) is fed the same
messages: both must publish the same body orientations and frame ids.
"""

import math
import os
import subprocess
import sys

from conftest import BAGS_DIR, REPO_ROOT, write_bag_slice
import numpy as np
import pytest

from estimator import bag as bagio
from estimator import cli
from estimator.mounting import Mounting
from estimator.params import load_settings
from estimator.replay import IMU_OUT_TOPIC, load_inputs, POSE_TOPIC, replay_bag
from estimator.tf_bag import TF_MESSAGE, TF_TOPIC

SLICE_S = 10.0
MOUNT = ['mounting_roll:=0.2', 'mounting_pitch:=-0.1', 'mounting_yaw:=1.5']


@pytest.fixture(scope='module')
def ned_slice(tmp_path_factory):
    """Write the first SLICE_S s of bags/auv_waves (NED, metadata kept); return its path."""
    return write_bag_slice(BAGS_DIR / 'auv_waves',
                           tmp_path_factory.mktemp('slice') / 'auv_slice', SLICE_S)


def _outputs(path):
    out = {POSE_TOPIC: [], IMU_OUT_TOPIC: [], TF_TOPIC: []}
    for topic, _, msg in bagio.iter_messages(path, list(out)):
        out[topic].append(msg)
    return out


def _q(o):
    return np.array([o.x, o.y, o.z, o.w])


def _replay(bag, out, overrides=(), stream=True):
    fs, ns = load_settings((), ['world_frame:=ned'] + list(overrides))
    result = replay_bag(bag, out, fs, ns, stream=stream)
    result.close()
    return _outputs(out)


def test_replay_output_frames_tf_and_mounting(ned_slice, tmp_path):
    plain = _replay(ned_slice, tmp_path / 'plain')
    n = len(plain[POSE_TOPIC])
    assert n > 900 and len(plain[TF_TOPIC]) == n == len(plain[IMU_OUT_TOPIC])
    assert {m.header.frame_id for m in plain[POSE_TOPIC]} == {'world_ned'}
    imu_frame = plain[IMU_OUT_TOPIC][0].header.frame_id
    tf0 = plain[TF_TOPIC][0].transforms[0]
    assert (tf0.header.frame_id, tf0.child_frame_id) == ('world_ned', imu_frame)
    np.testing.assert_array_equal(_q(tf0.transform.rotation),
                                  _q(plain[POSE_TOPIC][0].pose.orientation))

    mounted = _replay(ned_slice, tmp_path / 'mounted', MOUNT)
    sorted_path = _replay(ned_slice, tmp_path / 'sorted', MOUNT, stream=False)
    m = Mounting.from_settings(load_settings((), MOUNT)[1])
    for j in (0, n // 2, n - 1):
        p, mo = plain[POSE_TOPIC][j], mounted[POSE_TOPIC][j]
        np.testing.assert_allclose(_q(mo.pose.orientation), m.orientation(_q(p.pose.orientation)),
                                   atol=1e-12)
        imu_p, imu_m = plain[IMU_OUT_TOPIC][j], mounted[IMU_OUT_TOPIC][j]
        w_p = np.array([imu_p.angular_velocity.x, imu_p.angular_velocity.y,
                        imu_p.angular_velocity.z])
        w_m = np.array([imu_m.angular_velocity.x, imu_m.angular_velocity.y,
                        imu_m.angular_velocity.z])
        np.testing.assert_allclose(w_m, m.vectors(w_p), atol=1e-12)
        np.testing.assert_array_equal(imu_m.orientation_covariance,
                                      imu_p.orientation_covariance)
        tf = mounted[TF_TOPIC][j].transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ('world_ned', 'base_link')
        assert imu_m.header.frame_id == 'base_link'
        for topic, msgtype in ((POSE_TOPIC, bagio.POSE), (IMU_OUT_TOPIC, bagio.IMU),
                               (TF_TOPIC, TF_MESSAGE)):
            assert bagio.serialize(mounted[topic][j], msgtype) == \
                bagio.serialize(sorted_path[topic][j], msgtype), topic


def test_replay_cli_frame_from_metadata_and_explicit_ids(ned_slice, tmp_path, capsys):
    out = tmp_path / 'out'
    assert cli.main(['replay', str(ned_slice), '--output', str(out)]) == 0
    text = capsys.readouterr().out
    assert "world frame: ned (from the bag's metadata)" in text
    rmse = float(text.split('attitude error RMSE ')[1].split()[0])
    assert rmse < 30.0  # not the 175 deg of ENU on a NED bag
    assert cli.main(['replay', str(ned_slice), '--output', str(tmp_path / 'enu'),
                     '-p', 'world_frame:=enu', '-p', 'world_frame_id:=odom']) == 0
    text = capsys.readouterr().out
    assert 'world frame: enu (from the parameters; the bag declares ned)' in text
    poses = _outputs(tmp_path / 'enu')[POSE_TOPIC]
    assert {m.header.frame_id for m in poses} == {'odom'}


def _rclpy_imu(m):
    from sensor_msgs.msg import Imu

    out = Imu()
    out.header.stamp.sec, out.header.stamp.nanosec = m.header.stamp.sec, m.header.stamp.nanosec
    out.header.frame_id = m.header.frame_id
    for name in ('angular_velocity', 'linear_acceleration'):
        src, dst = getattr(m, name), getattr(out, name)
        dst.x, dst.y, dst.z = float(src.x), float(src.y), float(src.z)
    for name in ('angular_velocity_covariance', 'linear_acceleration_covariance',
                 'orientation_covariance'):
        setattr(out, name, [float(v) for v in getattr(m, name)])
    return out


def _rclpy_mag(m):
    from sensor_msgs.msg import MagneticField

    out = MagneticField()
    out.header.stamp.sec, out.header.stamp.nanosec = m.header.stamp.sec, m.header.stamp.nanosec
    out.header.frame_id = m.header.frame_id
    f = m.magnetic_field
    out.magnetic_field.x, out.magnetic_field.y, out.magnetic_field.z = \
        float(f.x), float(f.y), float(f.z)
    out.magnetic_field_covariance = [float(v) for v in m.magnetic_field_covariance]
    return out


class _Capture:
    def __init__(self):
        self.msgs = []

    def publish(self, msg):
        self.msgs.append(msg)

    def get_subscription_count(self):
        return 1  # the test itself (the node's diagnostics report it)


@pytest.fixture()
def rclpy_context():
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.mark.ros
def test_node_publishes_what_the_replay_writes(ned_slice, tmp_path, rclpy_context):
    """Mounting and frame ids: the node's outputs equal the replay's, message by message."""
    import rclpy

    from estimator.node import node_class

    overrides = ['world_frame:=ned'] + MOUNT
    replayed = _replay(ned_slice, tmp_path / 'r', MOUNT)
    params = [rclpy.Parameter(k, value=float(v) if k.startswith('mounting') else v)
              for k, v in (o.split(':=') for o in overrides)]
    node = node_class()(context=rclpy_context, namespace='/frames_test',
                        parameter_overrides=params)
    try:
        pose, imu, diag = _Capture(), _Capture(), _Capture()
        node._pose_pub, node._imu_pub, node._diag_pub = pose, imu, diag
        # the outputs are written while a subscription matches: these captures count as one
        node._pose_listened.publisher, node._imu_listened.publisher = pose, imu
        for _, kind, msg in load_inputs(ned_slice).events[:600]:
            if kind == 0:
                node._on_imu(_rclpy_imu(msg))
            else:
                node._on_mag(_rclpy_mag(msg))
        node._publish_diagnostics()
    finally:
        node.destroy_node()
    assert len(pose.msgs) > 400
    for j, (p, i) in enumerate(zip(pose.msgs, imu.msgs)):
        rp, ri = replayed[POSE_TOPIC][j], replayed[IMU_OUT_TOPIC][j]
        assert p.header.frame_id == rp.header.frame_id == 'world_ned'
        assert i.header.frame_id == ri.header.frame_id == 'base_link'
        np.testing.assert_allclose(_q(p.pose.orientation), _q(rp.pose.orientation), atol=1e-9)
        np.testing.assert_allclose(
            [i.linear_acceleration.x, i.linear_acceleration.y, i.linear_acceleration.z],
            [ri.linear_acceleration.x, ri.linear_acceleration.y, ri.linear_acceleration.z],
            atol=1e-12)
        np.testing.assert_allclose(i.orientation_covariance, ri.orientation_covariance,
                                   rtol=1e-6, atol=1e-15)
    (status,) = diag.msgs[0].status
    assert status.name == 'frames_test/attitude_estimator: filter'
    assert status.hardware_id == '/frames_test/attitude_estimator'


@pytest.mark.ros
def test_node_rate_check_in_diagnostics(rclpy_context):
    import rclpy

    from estimator.node import node_class

    node = node_class()(context=rclpy_context, namespace='/rate_test', parameter_overrides=[
        rclpy.Parameter('min_imu_rate', value=50.0)])
    try:
        diag = _Capture()
        node._diag_pub = diag
        for _ in range(3):
            node._publish_diagnostics()
    finally:
        node.destroy_node()
    status = diag.msgs[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values['events_in_window'] == '0' and status.level == bytes([2])
    assert 'no events recorded' in status.message or 'no IMU message' in status.message


def _tf2_msgs_importable():
    try:
        import tf2_msgs.msg  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.ros
def test_publish_tf_without_tf2_msgs_is_refused():
    if _tf2_msgs_importable():
        pytest.skip('tf2_msgs is installed here: publish_tf works')
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    result = subprocess.run(
        [sys.executable, '-m', 'estimator.node', '--ros-args', '-p', 'publish_tf:=true',
         '-r', '__ns:=/tf_refused'], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
        timeout=60)
    assert result.returncode == 1, result.stderr
    assert 'publish_tf: true needs the ROS package tf2_msgs' in result.stderr
    assert math.isfinite(len(result.stderr)) and 'Traceback' not in result.stderr


def _resolve(msg, path):
    """Return the field of ``msg`` a Foxglove message path names (up to its first ``.@``)."""
    fields = path.split('.@')[0]
    value = msg
    for part in [p for p in fields.split('.') if p]:
        name, _, index = part.partition('[')
        value = getattr(value, name)
        if index:
            value = value[int(index.rstrip(']'))]
    return value


def test_foxglove_layout_matches_the_output_bag(ned_slice, tmp_path):
    """Every panel of config/foxglove_layout.json reads a topic and field the bags have."""
    import json
    import re

    layout = json.loads((REPO_ROOT / 'config' / 'foxglove_layout.json').read_text())
    panels = layout['configById']

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node['first']) + leaves(node['second'])

    assert sorted(leaves(layout['layout'])) == sorted(panels)
    assert any(k.startswith('3D!') for k in panels)
    fs, ns = load_settings((), ['world_frame:=ned'])
    replay_bag(ned_slice, tmp_path / 'out', fs, ns).close()
    first = {}
    for bag in (tmp_path / 'out', ned_slice):
        for topic, _, msg in bagio.iter_messages(bag):
            first.setdefault(topic, msg)
    assert TF_TOPIC in first
    paths = [p['value'] for c in panels.values() for p in c.get('paths', [])]
    paths += [c['topicPath'] for c in panels.values() if 'topicPath' in c]
    paths += [c['topicToRender'] for c in panels.values() if 'topicToRender' in c]
    paths += list(panels['3D!attitude']['topics'])
    assert len(paths) >= 10
    for path in paths:
        topic = re.match(r'(/[\w/]+?)(?=\.|$)', path).group(1)
        assert topic in first, f'{path}: no {topic} in the output or input bag'
        value = _resolve(first[topic], path[len(topic):])
        if '.@rpy' in path:
            assert {'x', 'y', 'z', 'w'} <= set(vars(value)), path
        elif path.startswith('/imu/data.'):
            assert isinstance(float(value), float), path
