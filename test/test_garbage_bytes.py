"""Garbage bytes on both input topics of the real node, on both message paths: a fuzz test.

The node (``estimator.node``'s class on an executor thread of this process, as
``test_live_faults``; real rclpy, loopback DDS, reliable QoS so that nothing is lost) gets a
stream of good Imu messages, then ``N_PAYLOADS`` bad payloads published as serialized bytes on
``imu/data_raw`` and ``imu/mag`` (fixed seed), then good messages again. The payloads:

- truncated: a good message's CDR bytes cut short (1 byte up to one byte less than whole);
- oversized: a message followed by up to 2000 random bytes; rclpy's deserialisation reads the
  message and ignores the rest, so it is decoded (``raw``: by the counted fallback) and its
  zero stamp is rejected by the input rules (``imu_zero_stamp``, ``mag_zero_stamp``);
- random: 1-1000 random bytes, half of them behind a little-endian CDR encapsulation header.

Expected (both ``message_path`` values): the node never raises; every payload is counted, as
undecodable (``imu_undecodable``, ``mag_undecodable`` in the diagnostics) or by the input
rule that rejects its content; the counts equal those of the same codec run offline on the
same payloads; and the estimates after the garbage are exactly (1e-9) those of a core that
never saw it.
"""

import numpy as np
import pytest
from test_live_faults import _imu, context, live  # noqa: F401 (fixtures)

pytestmark = pytest.mark.ros

N_PAYLOADS = 3000  # per message path, half on each topic
BATCH = 80  # 40 per topic: within the subscriptions' depth (50, KEEP_LAST)
SEED = 15
DT_NS = 10_000_000
T0 = 1_800_000_000_000_000_000
GYRO = (0.02, -0.01, 0.3)


def _good(k):
    return _imu(T0 + k * DT_NS, gyro=GYRO)


def _payloads(rng, good_imu, good_mag, zero_imu, zero_mag):
    """Return ``[(topic, kind, bytes)]``: truncated, oversized and random, both topics."""
    out = []
    for i in range(N_PAYLOADS):
        topic = 'imu' if i % 2 == 0 else 'mag'
        good, zero = (good_imu, zero_imu) if topic == 'imu' else (good_mag, zero_mag)
        kind = ('truncated', 'oversized', 'random')[(i // 2) % 3]
        if kind == 'truncated':
            data = good[:int(rng.integers(1, len(good)))]
        elif kind == 'oversized':
            data = zero + bytes(rng.integers(0, 256, int(rng.integers(1, 2001)),
                                             dtype=np.uint8))
        else:
            data = bytes(rng.integers(0, 256, int(rng.integers(1, 1001)), dtype=np.uint8))
            if rng.random() < 0.5:
                data = b'\x00\x01\x00\x00' + data
        out.append((topic, kind, data))
    return out


def _codec(path):
    """Return the node's input codec of ``path`` (run offline on the payloads)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, MagneticField

    from estimator.node_io import ObjectCodec, RawCodec

    if path == 'raw':
        return RawCodec('world', deserialize_message, Imu, MagneticField)
    return ObjectCodec(deserialize_message, Imu, MagneticField)


def _offline(n_good):
    from estimator.core import EstimatorCore
    from estimator.settings import FilterSettings, NodeSettings

    core = EstimatorCore(FilterSettings(), NodeSettings())
    return {est.stamp_ns: est.orientation for est in
            (core.on_imu(_good(k)) for k in range(n_good)) if est is not None}


def _send_good(lv, ks):
    """Publish good IMU messages ``ks`` in batches, each received before the next is sent."""
    for start in range(0, len(ks), 50):
        batch = ks[start:start + 50]
        for k in batch:
            lv.imu_pub.publish(_good(k))
        last = T0 + batch[-1] * DT_NS
        lv.spin_until(lambda: lv.poses and lv.poses[-1][0] >= last, 10.0)


@pytest.mark.parametrize('path', ['raw', 'objects'])
def test_fuzzed_payloads_on_both_topics_are_counted_and_change_nothing(live, path):  # noqa: F811
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import MagneticField

    mag = MagneticField()
    mag.header.stamp.sec, mag.header.frame_id = 5, 'imu_link'
    mag.magnetic_field.x, mag.magnetic_field.z = 2e-5, -4e-5
    zero_mag = MagneticField()
    zero_mag.magnetic_field.x = 2e-5
    payloads = _payloads(np.random.default_rng(SEED), serialize_message(_good(0)),
                         serialize_message(mag), serialize_message(_imu(0)),
                         serialize_message(zero_mag))
    # What each payload must be counted as: the node's codec, run here on the same bytes.
    offline = _codec(path)
    decoded = {'imu': 0, 'mag': 0}
    for topic, kind, data in payloads:
        got = offline.imu(data) if topic == 'imu' else offline.mag(data)
        assert (got is not None) == (kind == 'oversized'), (kind, len(data))
        decoded[topic] += got is not None
    want_codec = dict(offline.counts)
    assert want_codec['imu_undecodable'] + want_codec['mag_undecodable'] + \
        sum(decoded.values()) == N_PAYLOADS

    lv = live(message_path=path, qos_reliability='reliable', diagnostics_period=0.2,
              mag_timeout=0.0)
    node = lv.node
    n_good = 600
    _send_good(lv, list(range(300)))
    before = dict(node.core.counters)
    assert before == {}, before
    for start in range(0, N_PAYLOADS, BATCH):
        batch = payloads[start:start + BATCH]
        for topic, _, data in batch:
            (lv.imu_pub if topic == 'imu' else lv.mag_pub).publish(data)
        sent = payloads[:start + len(batch)]
        want = {t: sum(1 for p in sent if p[0] == t) for t in ('imu', 'mag')}

        def counted():
            c, r = node._codec.counts, node.core.counters
            return (c['imu_undecodable'] + r.get('imu_zero_stamp', 0) == want['imu'] and
                    c['mag_undecodable'] + r.get('mag_zero_stamp', 0) == want['mag'])
        assert lv.spin_until(counted, 20.0), (start, node._codec.counts, node.core.counters)
    assert node._codec.counts == want_codec
    assert node.core.counters == {'imu_zero_stamp': decoded['imu'],
                                  'mag_zero_stamp': decoded['mag']}
    assert lv.thread.is_alive()
    # The filter is untouched: the estimates after the garbage are those of a clean core.
    n_before = len(lv.poses)
    _send_good(lv, list(range(300, n_good)))
    want_q = _offline(n_good)
    after = lv.poses[n_before:]
    assert len(after) >= 0.9 * (n_good - 300) and after[-1][0] == T0 + (n_good - 1) * DT_NS
    for t, q, _ in after:
        assert np.max(np.abs(np.array(q) - want_q[t])) < 1e-9, t
    # The diagnostics show the counts.
    assert lv.spin_until(lambda: lv.diags and lv.diags[-1][3].get('imu_undecodable') == str(
        want_codec['imu_undecodable']), 5.0), lv.diags[-1:]
    values = lv.diags[-1][3]
    assert values['mag_undecodable'] == str(want_codec['mag_undecodable'])
    assert values['rejected_imu_zero_stamp'] == str(decoded['imu'])
    assert values['message_path'] == path
