"""Independent anchors: known attitudes per world frame, replayed from a bag.

Each case is a body at rest in a known attitude. Its readings are written from physics, not
from the filter's code: the body axes are written by hand in world coordinates, and a
reading is the world vector (specific force ``+g`` up, the Earth's field pointing to magnetic
north and dipping below the horizon) projected onto them. The bag goes through the replay
(``replay_bag``, what ``estimator replay`` runs) and every estimate must equal the
quaternion written beside the case (x, y, z, w, the body's orientation in the world).

The differential tests (kernel against reference, M sets against each set alone) share the
frames and the magnetic reference with the code they check; these cases do not, so a swapped
axis (north and east of NED), a wrong sign of the declination or an inverted quaternion fails
here whatever the other tests say. The same bags go through the tuner's scoring too (the
kernel's batch of sets, ``estimator tune``), scored against the expected attitude as ground
truth.
"""

import json
import math

import numpy as np
import pytest

from estimator import bag as bagio
from estimator import tune
from estimator.replay import replay_bag
from estimator.settings import FilterSettings, NodeSettings

G = 9.80665  # m/s^2
FIELD = 50e-6  # T
DIP = math.radians(60.0)  # the field points 60 degrees below the horizon (northern hemisphere)
DECLINATION = math.radians(10.0)  # magnetic north 10 degrees east of true north
IMU_HZ, MAG_HZ, SECONDS = 100, 25, 0.5
T0_NS = 1_700_000_000_000_000_000
S = math.sqrt(0.5)
S5, C5, S40, C40 = (math.sin(math.radians(5.0)), math.cos(math.radians(5.0)),
                    math.sin(math.radians(40.0)), math.cos(math.radians(40.0)))

# World axes, written out per frame: up, true north, east (world coordinates).
WORLD = {
    'enu': {'up': (0, 0, 1), 'north': (0, 1, 0), 'east': (1, 0, 0)},
    'ned': {'up': (0, 0, -1), 'north': (1, 0, 0), 'east': (0, 1, 0)},
    'nwu': {'up': (0, 0, 1), 'north': (1, 0, 0), 'east': (0, -1, 0)},
}

# (frame, case, body x, y, z axes in world coordinates, declination, expected x, y, z, w).
CASES = [
    # ENU: the identity has body x east, y north, z up.
    ('enu', 'identity', (1, 0, 0), (0, 1, 0), (0, 0, 1), 0.0, (0, 0, 0, 1)),
    ('enu', 'x_north', (0, 1, 0), (-1, 0, 0), (0, 0, 1), 0.0, (0, 0, S, S)),
    ('enu', 'upside_down', (1, 0, 0), (0, -1, 0), (0, 0, -1), 0.0, (1, 0, 0, 0)),
    ('enu', 'x_up', (0, 0, 1), (0, 1, 0), (-1, 0, 0), 0.0, (0, -S, 0, S)),
    ('enu', 'cyclic', (0, 1, 0), (0, 0, 1), (1, 0, 0), 0.0, (0.5, 0.5, 0.5, 0.5)),
    # x toward magnetic north, 10 deg east of true north: yaw 80 deg about up.
    ('enu', 'declination',
     (math.sin(DECLINATION), math.cos(DECLINATION), 0),
     (-math.cos(DECLINATION), math.sin(DECLINATION), 0), (0, 0, 1),
     DECLINATION, (0, 0, S40, C40)),
    # NED: the identity has body x north, y east, z down.
    ('ned', 'identity', (1, 0, 0), (0, 1, 0), (0, 0, 1), 0.0, (0, 0, 0, 1)),
    ('ned', 'x_east', (0, 1, 0), (-1, 0, 0), (0, 0, 1), 0.0, (0, 0, S, S)),
    ('ned', 'upside_down', (1, 0, 0), (0, -1, 0), (0, 0, -1), 0.0, (1, 0, 0, 0)),
    ('ned', 'x_up', (0, 0, -1), (0, 1, 0), (1, 0, 0), 0.0, (0, S, 0, S)),
    ('ned', 'cyclic', (0, 1, 0), (0, 0, 1), (1, 0, 0), 0.0, (0.5, 0.5, 0.5, 0.5)),
    # x toward magnetic north: yaw +10 deg about down.
    ('ned', 'declination',
     (math.cos(DECLINATION), math.sin(DECLINATION), 0),
     (-math.sin(DECLINATION), math.cos(DECLINATION), 0), (0, 0, 1),
     DECLINATION, (0, 0, S5, C5)),
    # NWU: the identity has body x north, y west, z up.
    ('nwu', 'identity', (1, 0, 0), (0, 1, 0), (0, 0, 1), 0.0, (0, 0, 0, 1)),
    ('nwu', 'x_east', (0, -1, 0), (1, 0, 0), (0, 0, 1), 0.0, (0, 0, -S, S)),
    ('nwu', 'upside_down', (1, 0, 0), (0, -1, 0), (0, 0, -1), 0.0, (1, 0, 0, 0)),
    ('nwu', 'x_up', (0, 0, 1), (0, 1, 0), (-1, 0, 0), 0.0, (0, -S, 0, S)),
    ('nwu', 'cyclic', (0, 1, 0), (0, 0, 1), (1, 0, 0), 0.0, (0.5, 0.5, 0.5, 0.5)),
    # x toward magnetic north: yaw -10 deg about up (east is -y).
    ('nwu', 'declination',
     (math.cos(DECLINATION), -math.sin(DECLINATION), 0),
     (math.sin(DECLINATION), math.cos(DECLINATION), 0), (0, 0, 1),
     DECLINATION, (0, 0, -S5, C5)),
]


def _readings(frame, axes, declination):
    """Return the accelerometer (m/s^2) and magnetometer (T) readings in body axes.

    :param frame: ``enu``, ``ned`` or ``nwu``.
    :param axes: the body's x, y and z axes in world coordinates, three (3,) unit vectors.
    :param declination: angle from true to magnetic north, east positive, rad.
    """
    w = {k: np.array(v, dtype=float) for k, v in WORLD[frame].items()}
    specific_force = G * w['up']
    magnetic_north = math.cos(declination) * w['north'] + math.sin(declination) * w['east']
    field = FIELD * (math.cos(DIP) * magnetic_north - math.sin(DIP) * w['up'])
    body = np.array(axes, dtype=float)  # rows: body axes in the world
    return body @ specific_force, body @ field


def _write_bag(path, accel, mag, expected):
    """Write the stationary readings, the expected attitude as ground truth, and a sidecar.

    The BROAD sidecar (``<bag>.broad.json``) marks the whole bag as scored, so that the
    tuner's scoring (which otherwise skips the first 10 s) scores every sample.
    """
    imu_dt, mag_dt = 1_000_000_000 // IMU_HZ, 1_000_000_000 // MAG_HZ
    events = [(T0_NS + k * mag_dt, 0) for k in range(int(SECONDS * MAG_HZ))]
    events += [(T0_NS + k * imu_dt, 1) for k in range(int(SECONDS * IMU_HZ))]
    events.sort()  # a magnetometer sample goes before the IMU sample of the same stamp
    with bagio.BagWriter(path) as w:
        w.add_topic('/imu/data_raw', bagio.IMU)
        w.add_topic('/imu/mag', bagio.MAG)
        w.add_topic('/ground_truth/pose', bagio.POSE)
        for t, kind in events:
            if kind == 0:
                w.write('/imu/mag', t, bagio.mag_msg(t, 'imu_link', mag))
            else:
                w.write('/imu/data_raw', t, bagio.imu_msg(t, 'imu_link', (0, 0, 0), accel))
                w.write('/ground_truth/pose', t, bagio.pose_msg(t, 'world', expected))
    end = T0_NS + int(SECONDS * IMU_HZ) * imu_dt
    path.with_name(path.name + '.broad.json').write_text(json.dumps(
        {'movement_intervals': [{'start_stamp_ns': T0_NS, 'end_stamp_ns': end}]}))


def test_cases_are_right_handed_and_match_their_quaternion():
    """Check the table itself: right-handed axes, unit quaternions, one per case."""
    assert len({(c[0], c[1]) for c in CASES}) == len(CASES)
    for frame, name, x, y, z, _, q in CASES:
        x, y, z = (np.array(v, dtype=float) for v in (x, y, z))
        assert np.allclose(np.cross(x, y), z), (frame, name)
        assert math.isclose(float(np.dot(q, q)), 1.0), (frame, name)
        # The quaternion's rotation (Rodrigues, written out) takes world e_x to body x.
        e, w = np.array(q[:3], dtype=float), float(q[3])
        r = ((w * w - e @ e) * np.eye(3) + 2.0 * np.outer(e, e)
             + 2.0 * w * np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]]))
        assert np.allclose(r, np.column_stack([x, y, z])), (frame, name)


@pytest.mark.parametrize('learn', [True, False], ids=['learned_field', 'given_field'])
@pytest.mark.parametrize('frame,name,x,y,z,declination,expected', CASES,
                         ids=[f'{c[0]}-{c[1]}' for c in CASES])
def test_known_attitude_through_replay(tmp_path, frame, name, x, y, z, declination, expected,
                                       learn):
    accel, mag = _readings(frame, (x, y, z), declination)
    path = tmp_path / 'bag'
    _write_bag(path, accel, mag, expected)
    fs = FilterSettings(world_frame=frame, magnetic_declination=declination,
                        learn_magnetic_reference=learn, magnetic_dip=DIP,
                        magnetic_field_strength=FIELD)
    result = replay_bag(path, filter_settings=fs, node_settings=NodeSettings())
    q = result.q
    assert len(q) == int(SECONDS * IMU_HZ) and not result.counters
    # Sign invariant: q and -q are one attitude.
    dots = np.abs(q @ np.array(expected, dtype=float)) / np.linalg.norm(q, axis=1)
    err_deg = np.degrees(2.0 * np.arccos(np.clip(dots, -1.0, 1.0)))
    assert err_deg.max() < 0.01, (frame, name, err_deg.max(), q[-1])


@pytest.mark.parametrize('frame,name,x,y,z,declination,expected', CASES,
                         ids=[f'{c[0]}-{c[1]}' for c in CASES])
def test_known_attitude_through_the_tuner(tmp_path, frame, name, x, y, z, declination,
                                          expected):
    """Score the same bags with ``estimator tune``'s scoring (a kernel batch): zero error."""
    accel, mag = _readings(frame, (x, y, z), declination)
    path = tmp_path / 'bag'
    _write_bag(path, accel, mag, expected)
    fs = FilterSettings(world_frame=frame, magnetic_declination=declination)
    bag = tune.prepare_bag(path)
    (rmse_deg,) = tune.score_sets(bag, [fs], '9d')
    assert rmse_deg < 0.01, (frame, name, rmse_deg)
