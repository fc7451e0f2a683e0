"""Input recordings shared by the reference's and the kernel's tests.

A recording is a list of messages (``Msg``: kind, stamp, values, the raw covariance fields);
the backends read it as ``layout`` event arrays (``events``: the covariance fields decided by
``EstimatorCore``'s rule, ``core.message_covariance``).
"""

from dataclasses import dataclass, field
import functools
import math

import numpy as np

from estimator import quaternion as quat
from estimator.bag import load_arrays
from estimator.core import message_covariance
from estimator.filter import layout
from estimator.settings import FilterSettings, NodeSettings

G = 9.80665
T0 = 1_000_000_000  # first stamp, ns
FRAME_UP = {'enu': (0.0, 0.0, 1.0), 'ned': (0.0, 0.0, -1.0), 'nwu': (0.0, 0.0, 1.0)}
FRAME_NORTH = {'enu': (0.0, 1.0, 0.0), 'ned': (1.0, 0.0, 0.0), 'nwu': (1.0, 0.0, 0.0)}
NO_COV = (0.0,) * 9
UNKNOWN = (-1.0,) + (0.0,) * 8


@dataclass
class Msg:
    """One input message: ``kind`` layout.IMU / MAG, ``t`` stamp ns, ``v`` (6,) values.

    ``gyro_cov``, ``accel_cov`` (IMU) and ``mag_cov`` (MAG): the message's 9 covariance values.
    """

    kind: int
    t: int
    v: np.ndarray
    gyro_cov: tuple = NO_COV
    accel_cov: tuple = NO_COV
    mag_cov: tuple = NO_COV


@dataclass
class Case:
    """A test case: settings and a recording."""

    name: str
    msgs: list
    fs: FilterSettings = field(default_factory=FilterSettings)
    ns: NodeSettings = field(default_factory=NodeSettings)


def events(msgs):
    """Return ``(kinds, stamps, values, flags, covs)`` of a recording (layout's events).

    The covariance flags follow ``core.message_covariance``: unknown (all zero or
    ``[0] == -1``) no flag, invalid ``FLAG_COV_INVALID``, valid ``FLAG_COV_GIVEN`` + R.
    """
    n = len(msgs)
    kinds = np.array([m.kind for m in msgs], dtype=np.int8)
    stamps = np.array([m.t for m in msgs], dtype=np.int64)
    values = np.array([m.v for m in msgs], dtype=np.float64).reshape(n, 6)
    flags = np.zeros(n, dtype=np.int32)
    covs = np.zeros((n, 9))
    for i, m in enumerate(msgs):
        raw = m.accel_cov if m.kind == layout.IMU else m.mag_cov
        if m.kind == layout.IMU:
            if m.gyro_cov[0] == -1.0:
                flags[i] |= layout.FLAG_NO_GYRO
            if m.accel_cov[0] == -1.0:
                flags[i] |= layout.FLAG_NO_ACCEL
        r = message_covariance(raw)
        if r is False:
            flags[i] |= layout.FLAG_COV_INVALID
        elif r is not None:
            flags[i] |= layout.FLAG_COV_GIVEN
            covs[i] = r.reshape(9)
    return kinds, stamps, values, flags, covs


# ----------------------------------------------------------------------------- recordings


def _exp(w, dt):
    rate = float(np.linalg.norm(w))
    if rate == 0.0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    half = 0.5 * rate * dt
    return np.r_[math.sin(half) * w / rate, math.cos(half)]


def motion(n=400, seed=0, rate_hz=100.0, frame='enu', mag_every=2, rest=(0, 120),
           spin=(150, 200), spin_rate=(3.0, -2.0, 4.0), ext_accel=(230, 260),
           magnet=(290, 350), magnet_field=(3e-5, 0.0, 2e-5), bias=(0.01, -0.02, 0.005),
           dip=1.0, strength=5e-5):
    """Return a recording of a vehicle with rest, turns, a spin, a push and a magnet.

    Rest, a fast spin, an external acceleration burst and a magnet near the sensor are given
    as index ranges of IMU samples; between them the vehicle turns slowly.

    :param n: number of IMU samples; a magnetometer sample follows every ``mag_every``-th.
    :param frame: world frame of gravity and the field.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    dt_ns = int(round(dt * 1e9))
    up = np.array(FRAME_UP[frame])
    north = np.array(FRAME_NORTH[frame])
    m_world = strength * (math.cos(dip) * north - math.sin(dip) * up)
    q = quat.from_euler(0.2, -0.1, 0.7)
    out = []
    for i in range(n):
        t = T0 + i * dt_ns
        if rest[0] <= i < rest[1]:
            w = np.zeros(3)
        elif spin[0] <= i < spin[1]:
            w = np.array(spin_rate)
        else:
            w = np.array([0.3 * math.sin(0.05 * i), 0.2 * math.cos(0.03 * i), 0.4])
        q = quat.normalize(quat.multiply(q, _exp(w, dt)))
        c = quat.rotation_matrix(q)
        ext = np.array([4.0, -3.0, 2.0]) if ext_accel[0] <= i < ext_accel[1] else np.zeros(3)
        noise = 1e-4 if rest[0] <= i < rest[1] else 1e-3
        gyro = w + np.array(bias) + rng.normal(0.0, noise, 3)
        accel = c @ (G * up + ext) + rng.normal(0.0, 0.02, 3)
        out.append(Msg(layout.IMU, t, np.r_[gyro, accel]))
        if mag_every and i % mag_every == 0:
            field_w = m_world + (np.array(magnet_field) if magnet[0] <= i < magnet[1] else 0.0)
            mag = c @ field_w + rng.normal(0.0, 2e-7, 3)
            out.append(Msg(layout.MAG, t + dt_ns // 2, np.r_[mag, 0.0, 0.0, 0.0]))
    return out


def messy(msgs, seed=1):
    """Return ``msgs`` with bad input mixed in: every kind of rejection and skip."""
    rng = np.random.default_rng(seed)
    out = list(msgs)
    imu = [k for k, m in enumerate(out) if m.kind == layout.IMU]
    mags = [k for k, m in enumerate(out) if m.kind == layout.MAG]

    def imu_at(k, **change):
        m = out[imu[k]]
        return Msg(layout.IMU, change.pop('t', m.t), change.pop('v', m.v.copy()), **change)

    def mag_at(k, **change):
        m = out[mags[k]]
        return Msg(layout.MAG, change.pop('t', m.t), change.pop('v', m.v.copy()), **change)

    nan_v = out[imu[40]].v.copy()
    nan_v[4] = math.nan
    big = out[imu[41]].v.copy()
    big[0] = 2e3
    zero_acc = out[imu[42]].v.copy()
    zero_acc[3:6] = 0.0
    sat = out[imu[43]].v.copy()
    sat[5] = 60.0
    spin = out[imu[44]].v.copy()
    spin[2] = 40.0
    off = out[imu[45]].v.copy()
    off[3:6] *= 1.8
    mag_nan = out[mags[30]].v.copy()
    mag_nan[1] = math.inf
    mag_big = out[mags[31]].v.copy()
    mag_big[0] = 2.0
    spike = out[mags[32]].v.copy()
    spike[0:3] *= 5.0
    cov_bad = (1.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # not symmetric
    cov_ok = tuple(np.diag([0.01, 0.02, 0.03]).reshape(9))
    mag_cov_ok = tuple(np.diag([4e-12, 4e-12, 9e-12]).reshape(9))
    inserts = [
        (imu[40], imu_at(40, v=nan_v)),                              # imu_nonfinite
        (imu[41], imu_at(41, v=big)),                                # imu_implausible
        (imu[42] + 1, imu_at(42, t=out[imu[42]].t + 1000, gyro_cov=UNKNOWN)),  # no gyro
        (imu[43], imu_at(43, t=0)),                                  # imu_zero_stamp
        (imu[44] + 1, imu_at(44)),                                   # duplicate stamp
        (imu[46] + 1, imu_at(45)),                                   # out of order
        (mags[30], mag_at(30, v=mag_nan)),                           # mag_nonfinite
        (mags[31], mag_at(31, v=mag_big)),                           # mag_implausible
        (mags[33], mag_at(33, t=0)),                                 # mag_zero_stamp
        (mags[34], mag_at(34, t=out[mags[34]].t - 200_000_000)),     # mag_stale
    ]
    replace = {
        imu[47]: imu_at(47, accel_cov=UNKNOWN),                      # accel_not_provided
        imu[48]: imu_at(48, v=zero_acc),                             # accel_free_fall
        imu[49]: imu_at(49, v=sat),                                  # accel_saturated
        imu[50]: imu_at(50, v=spin),                                 # gyro_saturated
        imu[51]: imu_at(51, v=off),                                  # accel_off_gravity
        imu[52]: imu_at(52, accel_cov=cov_bad),                      # accel_cov_invalid
        imu[53]: imu_at(53, accel_cov=cov_ok),                       # message R
        mags[35]: mag_at(35, mag_cov=cov_bad),                       # mag_cov_invalid
        mags[36]: mag_at(36, mag_cov=mag_cov_ok),                    # message R
        mags[32]: mag_at(32, v=spike),                               # a magnetometer spike
    }
    out = [replace.get(k, m) for k, m in enumerate(out)]
    for k, m in sorted(inserts, key=lambda p: -p[0]):
        out.insert(k, m)
    # A gap (> max_dt) and a jump back in time (> time_jump_threshold) near the end: both
    # re-initialise the filter.
    k = [j for j, m in enumerate(out) if m.kind == layout.IMU][-60]
    out = out[:k] + [Msg(m.kind, m.t + 2_000_000_000, m.v, m.gyro_cov, m.accel_cov,
                         m.mag_cov) for m in out[k:]]
    k2 = [j for j, m in enumerate(out) if m.kind == layout.IMU][-30]
    out = out[:k2] + [Msg(m.kind, m.t - 5_000_000_000, m.v, m.gyro_cov, m.accel_cov,
                          m.mag_cov) for m in out[k2:]]
    del rng
    return out


def first_unusable(msgs):
    """Return ``msgs`` starting with IMU samples that give no tilt and an early field."""
    m0 = msgs[0]
    zero = m0.v.copy()
    zero[3:6] = 0.0
    mag = next(m for m in msgs if m.kind == layout.MAG)
    early = [Msg(layout.MAG, m0.t - 3_000_000, mag.v.copy()),
             Msg(layout.IMU, m0.t - 2_000_000, zero),
             Msg(layout.IMU, m0.t - 1_000_000, m0.v.copy(), accel_cov=UNKNOWN)]
    return early + list(msgs)


@functools.lru_cache(maxsize=4)
def bag_arrays(path):
    """Return ``estimator.bag.load_arrays(path)`` (read once per test session)."""
    return load_arrays(path)


def bag_messages(path, start=0, stop=None):
    """Return the messages ``start:stop`` of a bag (in the replay's order) as ``Msg``."""
    a = bag_arrays(str(path))
    sl = slice(start, stop)
    return [Msg(int(k), int(t), v.copy()) for k, t, v in
            zip(a.kinds[sl], a.stamps_ns[sl], a.values[sl])]
