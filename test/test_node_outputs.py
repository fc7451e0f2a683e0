"""The node writes an output only when a subscription matches it, and honours output_reliability.

``node_io.Listened`` keeps each output publisher's matched count from its matched events and,
while that count is 0, asks the publisher: an output nobody subscribes to is neither
serialised nor written, and a subscriber gets every estimate from its match on, also before
the node's executor took the matched event. Both message paths (raw bytes, rclpy objects) are
checked, and ``output_reliability`` sets the QoS of ``attitude/pose`` and ``imu/data``.
"""

import time

import numpy as np
import pytest

from estimator import bag
from estimator.node_io import Listened

T0 = 1_700_000_000_000_000_000

pytestmark = pytest.mark.ros


class _Info:
    def __init__(self, count):
        self.current_count = count


class _Publisher:
    def __init__(self, count):
        self.count = count
        self.asked = 0

    def get_subscription_count(self):
        self.asked += 1
        return self.count


def test_listened_asks_the_publisher_only_while_no_match_is_known():
    pub = _Publisher(0)
    lis = Listened()
    lis.publisher = pub
    assert not lis.any() and pub.asked == 1
    pub.count = 1  # matched in DDS, its event not taken yet
    assert lis.any() and pub.asked == 2
    lis.on_matched(_Info(2))
    assert lis.any() and lis.any() and pub.asked == 2  # no call while a match is known
    lis.on_matched(_Info(0))
    pub.count = 0
    assert not lis.any() and pub.asked == 3


def _imu(k, rng):
    return bag.serialize(bag.imu_msg(T0 + k * 10_000_000, 'imu', rng.normal(size=3) * 0.1,
                                     [0.1, -0.2, 9.8] + rng.normal(size=3) * 0.01))


def _wait(cond, what, timeout=30.0, spin=None):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out waiting for {what}')
        if spin is not None:
            spin()
        else:
            time.sleep(0.01)


class _Counting:
    """A publisher handle that counts ``publish_raw`` calls and passes them on."""

    def __init__(self, handle):
        self._handle, self.calls = handle, 0

    def __enter__(self):
        self._handle.__enter__()
        return self

    def __exit__(self, *exc):
        return self._handle.__exit__(*exc)

    def publish_raw(self, data):
        self.calls += 1
        self._handle.publish_raw(data)


@pytest.fixture
def ros_context():
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _spinner(ctx, node):
    """Return a function that spins ``node`` once (an executor of ``ctx``, 50 ms at most)."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return lambda: ex.spin_once(timeout_sec=0.05)


def _node(ctx, ns, **params):
    from rclpy.parameter import Parameter

    from estimator.node import node_class

    return node_class()(context=ctx, namespace=ns, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()])


def test_raw_path_writes_only_subscribed_outputs_from_the_match_on(ros_context):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Imu

    rng = np.random.default_rng(3)
    node = _node(ros_context, '/outputs_raw')
    listener = rclpy.create_node('listener', context=ros_context, namespace='/outputs_raw')
    spin_listener = _spinner(ros_context, listener)
    try:
        pose_h, imu_h = _Counting(node._pose_handle), _Counting(node._imu_handle)
        node._pose_handle, node._imu_handle = pose_h, imu_h
        for k in range(5):  # nobody subscribed: filtered, not written
            node._on_imu_raw(_imu(k, rng))
        assert node.core.imu_count == 5 and node._gate.published == 5
        assert (pose_h.calls, imu_h.calls) == (0, 0)
        poses = []
        listener.create_subscription(PoseStamped, 'attitude/pose', poses.append, 100)
        # Matched in DDS, the node's matched event not taken (nothing spins the node): the
        # publisher is asked and the pose written; imu/data still has no subscriber.
        _wait(lambda: node._pose_pub.get_subscription_count() == 1, 'the pose match')
        assert node._pose_listened.count == 0
        for k in range(5, 10):
            node._on_imu_raw(_imu(k, rng))
        assert (pose_h.calls, imu_h.calls) == (5, 0)
        _wait(lambda: len(poses) == 5, 'five poses',
              spin=spin_listener)
        stamps = [p.header.stamp.sec * 1_000_000_000 + p.header.stamp.nanosec for p in poses]
        assert stamps == [T0 + k * 10_000_000 for k in range(5, 10)]
        # The matched events taken: the counts are known without asking.
        imus = []
        listener.create_subscription(Imu, 'imu/data', imus.append, 100)
        _wait(lambda: node._pose_listened.count == 1 and node._imu_listened.count == 1,
              'the matched events', spin=_spinner(ros_context, node))
        for k in range(10, 13):
            node._on_imu_raw(_imu(k, rng))
        assert (pose_h.calls, imu_h.calls) == (8, 3)
        _wait(lambda: len(imus) == 3 and len(poses) == 8, 'the outputs',
              spin=spin_listener)
        assert imus[0].header.stamp.nanosec == (T0 + 10 * 10_000_000) % 1_000_000_000
    finally:
        listener.destroy_node()
        node.destroy_node()


def test_objects_path_skips_the_unsubscribed_output(ros_context):
    import rclpy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu

    rng = np.random.default_rng(5)
    node = _node(ros_context, '/outputs_objects', message_path='objects')
    listener = rclpy.create_node('listener', context=ros_context,
                                 namespace='/outputs_objects')
    spin_listener = _spinner(ros_context, listener)
    written = {'pose': 0, 'imu': 0}
    try:
        for name, pub in (('pose', node._pose_pub), ('imu', node._imu_pub)):
            publish = pub.publish

            def counted(msg, name=name, publish=publish):
                written[name] += 1
                publish(msg)

            pub.publish = counted
        imus = []
        listener.create_subscription(Imu, 'imu/data', imus.append, 100)
        _wait(lambda: node._imu_pub.get_subscription_count() == 1, 'the imu/data match')
        for k in range(4):
            node._on_imu(deserialize_message(_imu(k, rng), Imu))
        assert written == {'pose': 0, 'imu': 4}
        _wait(lambda: len(imus) == 4, 'four output Imu messages',
              spin=spin_listener)
        assert all(abs(np.linalg.norm([m.orientation.x, m.orientation.y, m.orientation.z,
                                       m.orientation.w]) - 1.0) < 1e-9 for m in imus)
    finally:
        listener.destroy_node()
        node.destroy_node()


@pytest.mark.parametrize('reliability', ['reliable', 'best_effort'])
def test_output_reliability_sets_the_writers_qos(ros_context, reliability):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    want = {'reliable': ReliabilityPolicy.RELIABLE,
            'best_effort': ReliabilityPolicy.BEST_EFFORT}[reliability]
    ns = f'/outputs_qos_{reliability}'
    kwargs = {} if reliability == 'reliable' else {'output_reliability': reliability}
    node = _node(ros_context, ns, **kwargs)
    listener = rclpy.create_node('listener', context=ros_context, namespace=ns)
    spin_listener = _spinner(ros_context, listener)
    try:
        for topic in ('attitude/pose', 'imu/data'):
            infos = node.get_publishers_info_by_topic(f'{ns}/{topic}')
            assert [i.qos_profile.reliability for i in infos] == [want], topic
        # A best-effort subscriber matches either; a reliable one only the reliable writer.
        best = []
        listener.create_subscription(
            PoseStamped, 'attitude/pose', best.append,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        listener.create_subscription(
            PoseStamped, 'attitude/pose', lambda m: None,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        matched = 2 if reliability == 'reliable' else 1
        _wait(lambda: node._pose_pub.get_subscription_count() == matched, 'the matches',
              timeout=10.0)
        time.sleep(0.3)  # a reliable reader that would match a best-effort writer has by now
        assert node._pose_pub.get_subscription_count() == matched
        rng = np.random.default_rng(6)
        node._on_imu_raw(_imu(0, rng))
        _wait(lambda: len(best) == 1, 'the pose',
              spin=spin_listener)
    finally:
        listener.destroy_node()
        node.destroy_node()


def test_reliability_policy_names():
    from rclpy.qos import ReliabilityPolicy

    from estimator.node_io import reliability_policy
    from estimator.settings import QOS_RELIABILITIES

    got = {n: reliability_policy(n) for n in QOS_RELIABILITIES}
    assert got == {'reliable': ReliabilityPolicy.RELIABLE,
                   'best_effort': ReliabilityPolicy.BEST_EFFORT}
    with pytest.raises(ValueError, match='reliable or best_effort'):
        reliability_policy('system_default')
