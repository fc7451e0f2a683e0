"""Simulate IMU and magnetometer data with ground truth and write it as a rosbag2 bag.

Three scenarios, and magnetic hull disturbances to add to any of them:

``seed``
    The seed note's reference scenario (seed-notes section 4): 50 Hz for 200 s in a
    North-West-Up world, a rate profile with one rotation axis at a time and then all three
    fast, white sensor noise and a constant gyro bias.
``auv``
    An AUV at sea, North-East-Down world: 100 Hz IMU, 25 Hz magnetometer on its own stamps,
    wave-induced roll and pitch, slow turns, surge accelerations and heave, MEMS-grade noise
    with biases (gyro bias with a slow random walk).

``turntable``
    A body that keeps turning (40 deg/s about z, wobbling about x and y) in an ENU world and
    moves along x: the base of the hull disturbances' tests.

Hull disturbances (``--disturbance``, ``hull_disturbance``): a magnet attached to the body
for part of the run (hard and soft iron turning with it), thruster currents (a body-fixed
offset proportional to the thrust), a stationary magnet passed by (a dipole in the world), a
permanent change of the ambient field, a 20x spike on one axis.

Bag topics: ``/imu/data_raw`` (sensor_msgs/Imu, frame ``imu_link``, no orientation:
``orientation_covariance[0] = -1``), ``/imu/mag`` (sensor_msgs/MagneticField, tesla,
``imu_link``) and ``/ground_truth/pose`` (geometry_msgs/PoseStamped, frame ``world``, the
true orientation of ``imu_link`` in the world at every IMU stamp). Log time = header stamp.
metadata.yaml ``custom_data`` records how the data and its truth were made (keys
``scenario.*``, JSON values).

Usage: ``estimator simulate {seed,auv,turntable} --output BAG [--seed N]
[--truth substeps|suh3] [--substeps N] [--duration S] [--storage mcap|sqlite3] [--overwrite]
[--disturbance KIND ...]``.
"""

from dataclasses import dataclass, field, replace
import json
import math
import sys

import numpy as np

from estimator import bag as bagio
from estimator import quaternion as qm

# Every simulated bag starts at this stamp (2023-11-14T22:13:20Z): a plausible time base that
# is the same for every run, so that equal seeds give identical bags.
T0_NS = 1_700_000_000_000_000_000

IMU_TOPIC = '/imu/data_raw'
MAG_TOPIC = '/imu/mag'
GT_TOPIC = '/ground_truth/pose'
IMU_FRAME = 'imu_link'
WORLD_FRAME_ID = 'world'

# --- seed scenario constants (seed-notes section 4) ---
SEED_DT = 0.02
SEED_STEPS = 10_000
SEED_GRAVITY = 9.805185
SEED_G = np.array([0.0, 0.0, SEED_GRAVITY])  # NWU: at rest the accelerometer reads +g up
SEED_M = np.array([23.482, 0.0, -40.850]) * 1e-6  # T, NWU (points north and down)
SEED_GYRO_VAR = 3.6e-5  # (rad/s)^2
SEED_ACCEL_VAR = 2.304e-3  # (m/s^2)^2
SEED_MAG_VAR = 4.0  # uT^2
SEED_GYRO_BIAS = np.array([-0.019, 0.013, -0.006])  # rad/s
TRUTH_MODES = ('substeps', 'suh3')

# The fast segment of the seed scenario: per-axis rate = env(t) * (c + a sin(2 pi f t + p)).
_FAST_C = np.array([9.2, -8.2, 7.2])
_FAST_A = np.array([1.7, 1.7, 1.7])
_FAST_F = np.array([0.08, 0.11, 0.14])
_FAST_P = np.array([0.0, 1.0, 2.0])


@dataclass
class Scenario:
    """A simulated run: sensor samples, ground truth and how they were made.

    Frames: the body is ``imu_link``; ``q_true`` is its orientation in the world frame
    (x, y, z, w; ``C(q_true)`` maps world coordinates to body coordinates).

    :param name: ``seed``, ``auv`` or ``turntable``.
    :param seed: the random seed of the noise.
    :param truth_mode: how ``q_true`` was made: ``substeps``, ``suh3`` or ``analytic``.
    :param world_frame: ``nwu``, ``ned`` or ``enu``.
    :param description: one paragraph for people (also written to the bag).
    :param dt: IMU sample period in s.
    :param stamps_ns: (N,) int64 IMU stamps.
    :param gyro: (N, 3) gyro samples in rad/s, body axes (truth + bias + noise).
    :param accel: (N, 3) accelerometer samples (specific force) in m/s^2, body axes.
    :param mag_stamps_ns: (M,) int64 magnetometer stamps.
    :param mag: (M, 3) magnetometer samples in T, body axes.
    :param q_true: (N, 4) true orientation at the IMU stamps.
    :param omega_true: (N, 3) true body rate in rad/s at the IMU stamps.
    :param gyro_bias: (N, 3) true gyro bias in rad/s.
    :param accel_bias: (N, 3) true accelerometer bias in m/s^2.
    :param g: (3,) specific force at rest in world coordinates, m/s^2 (+g on the up axis:
        ``[0, 0, g]`` in NWU, ``[0, 0, -g]`` in NED).
    :param m: (3,) magnetic field in world coordinates, T.
    :param noise: per-axis white-noise standard deviations: ``gyro`` rad/s, ``accel``
        m/s^2, ``mag`` T, plus scenario-specific entries.
    :param position: (N, 3) position in the world in m (zeros when the body does not move).
    :param params: further scenario parameters written to the bag's metadata.
    """

    name: str
    seed: int
    truth_mode: str
    world_frame: str
    description: str
    dt: float
    stamps_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mag_stamps_ns: np.ndarray
    mag: np.ndarray
    q_true: np.ndarray
    omega_true: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    g: np.ndarray
    m: np.ndarray
    noise: dict
    position: np.ndarray
    params: dict = field(default_factory=dict)


# --- smooth building blocks -------------------------------------------------------------------

def _smoothstep(x):
    """Return the quintic smoothstep of ``x`` clipped to [0, 1] and its derivative in x."""
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (10.0 - 15.0 * x + 6.0 * x * x), 30.0 * x * x * (1.0 - x) ** 2


def _ramp_then_drop(t, start, end, peak, drop=2.0):
    """Return a rate rising from 0 at ``start`` to ``peak`` and back to 0 at ``end``.

    It reaches ``peak`` at ``end - drop`` and falls within the last ``drop`` seconds; both
    parts are quintic smoothsteps (C2 continuous).
    """
    up, _ = _smoothstep((t - start) / (end - drop - start))
    down, _ = _smoothstep((t - (end - drop)) / drop)
    return peak * up * (1.0 - down)


def seed_rate(t):
    """Return the true body rate of the seed scenario at times ``t`` (rad/s, body axes).

    0-50 s still; 50-70 s ``w_x`` rises smoothly to 2 rad/s at 68 s and falls back to 0 at
    70 s; still; 80-100 s the same for ``w_y`` up to 1 rad/s; still; 110-130 s ``w_z`` up to
    1 rad/s; still; 140-170 s all axes: ``env(t) * (c + a sin(2 pi f t + p))`` with
    ``c = [9.2, -8.2, 7.2]``, ``a = 1.7``, ``f = [0.08, 0.11, 0.14]`` Hz, ``p = [0, 1, 2]``
    rad, and an envelope rising over 140-142 s and falling over 168-170 s (magnitude
    11.4-16.9 rad/s on the plateau 142-168 s); still to the end. All pieces are quintic
    smoothsteps, so the rate is C2.

    :param t: times in s from the first sample, shape (N,).
    :returns: shape (N, 3).
    """
    t = np.asarray(t, dtype=float)
    w = np.zeros(t.shape + (3,))
    w[..., 0] = _ramp_then_drop(t, 50.0, 70.0, 2.0)
    w[..., 1] = _ramp_then_drop(t, 80.0, 100.0, 1.0)
    w[..., 2] = _ramp_then_drop(t, 110.0, 130.0, 1.0)
    env_up, _ = _smoothstep((t - 140.0) / 2.0)
    env_down, _ = _smoothstep((t - 168.0) / 2.0)
    env = env_up * (1.0 - env_down)
    fast = _FAST_C + _FAST_A * np.sin(2.0 * math.pi * _FAST_F * t[..., None] + _FAST_P)
    return w + env[..., None] * fast


# --- truth integration ------------------------------------------------------------------------

def integrate_substeps(rate_fn, times, q0=qm.IDENTITY, substeps=20):
    """Integrate ``dq/dt = 1/2 q (x) [w(t), 0]`` finely between sample times.

    Each interval ``[t_k, t_k+1]`` is cut into ``substeps`` equal parts; over each part the
    rate is held at its value at the part's midpoint and the exact exponential is applied
    (``quaternion.exp_increment``): a second-order method with steps of ``dt / substeps``.

    :param rate_fn: ``w = rate_fn(t)``: body rate in rad/s, shape (len(t), 3).
    :param times: sample times in s, shape (N,), increasing.
    :param q0: orientation at ``times[0]``, x, y, z, w.
    :param substeps: parts per interval, >= 1.
    :returns: (N, 4) orientation at every sample time.
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f'substeps must be an integer >= 1, got {substeps!r}')
    substeps = int(substeps)
    times = np.asarray(times, dtype=float)
    n = len(times)
    q = np.empty((n, 4))
    q[0] = qm.normalize(q0)
    if n == 1:
        return q
    dts = np.diff(times)
    if np.any(dts <= 0.0):
        raise ValueError('times must be increasing')
    h = dts / substeps
    # Product of the sub-step increments of every interval, vectorised over the intervals.
    inc = None
    for j in range(substeps):
        w = rate_fn(times[:-1] + (j + 0.5) * h)
        a = _exp_increments(w, h)
        inc = a if inc is None else qm.multiply(inc, a)
    cur = [float(v) for v in q[0]]
    for k in range(n - 1):
        b = inc[k]
        x1, y1, z1, w1 = cur
        x2, y2, z2, w2 = float(b[0]), float(b[1]), float(b[2]), float(b[3])
        x = w1 * x2 + w2 * x1 + y1 * z2 - z1 * y2
        y = w1 * y2 + w2 * y1 + z1 * x2 - x1 * z2
        z = w1 * z2 + w2 * z1 + x1 * y2 - y1 * x2
        w_ = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
        s = 1.0 / math.sqrt(x * x + y * y + z * z + w_ * w_)
        cur = [x * s, y * s, z * s, w_ * s]
        q[k + 1] = cur
    return q


def _exp_increments(w, h):
    """Return exact increments ``exp(h/2 [w, 0])`` for per-row rates and step lengths."""
    rate = np.linalg.norm(w, axis=1)
    half = 0.5 * rate * h
    small = half < 1e-4
    sinc = np.where(small, 0.5 * h * (1.0 - half ** 2 / 6.0),
                    np.sin(half) / np.where(small, 1.0, rate))
    return np.concatenate([w * sinc[:, None], np.cos(half)[:, None]], axis=1)


def integrate_suh3(omega, dt, q0=qm.IDENTITY):
    """Integrate sampled rates the way the seed note's reference made its truth.

    ``q[k] = suh_third_order_step(q[k-1], omega[k], omega[k-1], dt)`` (the filter's own
    integrator, as the filter applies it at sample k), with ``q[0] = q0``.

    :param omega: (N, 3) body rates in rad/s at the samples.
    :param dt: sample period in s.
    :param q0: orientation at sample 0.
    :returns: (N, 4).
    """
    omega = np.asarray(omega, dtype=float)
    q = np.empty((len(omega), 4))
    q[0] = qm.normalize(q0)
    for k in range(1, len(omega)):
        q[k] = qm.suh_third_order_step(q[k - 1], omega[k], omega[k - 1], dt)
    return q


# --- scenarios --------------------------------------------------------------------------------

def seed_scenario(seed=0, truth='substeps', substeps=20, duration=None):
    """Return the seed note's reference scenario (seed-notes section 4).

    50 Hz (dt = 0.02 s), 10 000 samples (200 s), NWU world, ``g = [0, 0, 9.805185]``,
    ``m = [23.482, 0, -40.850]`` uT; the rate profile of ``seed_rate``; noise variances per
    axis gyro 3.6e-5 (rad/s)^2, accelerometer 2.304e-3 (m/s^2)^2, magnetometer 4 uT^2; gyro
    bias ``[-0.019, 0.013, -0.006]`` rad/s, no accelerometer bias; magnetometer on the IMU
    stamps. Sample 0 is at rest with ``q_true = identity`` (body axes = world axes). Sample k:
    ``gyro = w(t_k) + b + n_g``, ``accel = C(q_k) g + n_a``, ``mag = C(q_k) m + n_m``.

    :param seed: seed of ``numpy.random.default_rng`` for the noise.
    :param truth: ``substeps``: fine integration of the continuous rate
        (``integrate_substeps``); ``suh3``: the reference's way, Suh's third-order step at dt on
        the sampled true rates (``integrate_suh3``).
    :param substeps: parts per sample interval for ``substeps`` truth.
    :param duration: length in s (default 200 s = 10 000 samples); the profile is still after
        200 s.
    """
    if truth not in TRUTH_MODES:
        raise ValueError(f'truth must be one of {", ".join(TRUTH_MODES)}, got {truth!r}')
    n = SEED_STEPS if duration is None else int(round(float(duration) / SEED_DT))
    if n < 2:
        raise ValueError(f'duration must be at least {2 * SEED_DT} s, got {duration!r}')
    step_ns = int(round(SEED_DT * 1e9))
    stamps = T0_NS + np.arange(n, dtype=np.int64) * step_ns
    t = np.arange(n) * SEED_DT
    omega = seed_rate(t)
    if truth == 'suh3':
        q_true = integrate_suh3(omega, SEED_DT)
    else:
        q_true = integrate_substeps(seed_rate, t, substeps=substeps)
    rng = np.random.default_rng(seed)
    gyro_std = math.sqrt(SEED_GYRO_VAR)
    accel_std = math.sqrt(SEED_ACCEL_VAR)
    mag_std = math.sqrt(SEED_MAG_VAR) * 1e-6
    c = qm.rotation_matrix(q_true)
    bias = np.broadcast_to(SEED_GYRO_BIAS, (n, 3)).copy()
    gyro = omega + bias + rng.normal(0.0, gyro_std, size=(n, 3))
    accel = c @ SEED_G + rng.normal(0.0, accel_std, size=(n, 3))
    mag = c @ SEED_M + rng.normal(0.0, mag_std, size=(n, 3))
    truth_text = (f'fine integration of the continuous rate, {substeps} exact-exponential '
                  f'sub-steps per sample' if truth == 'substeps' else
                  'Suh third-order step at dt on the sampled true rates, as the reference did')
    return Scenario(
        name='seed', seed=int(seed), truth_mode=truth, world_frame='nwu',
        description=('Seed note reference scenario (seed-notes section 4): 50 Hz, NWU, '
                     'still 0-50 s, w_x to 2 rad/s 50-70 s, w_y to 1 rad/s 80-100 s, w_z to '
                     '1 rad/s 110-130 s, all axes 11-17 rad/s 140-170 s, still to 200 s; '
                     f'truth: {truth_text}.'),
        dt=SEED_DT, stamps_ns=stamps, gyro=gyro, accel=accel, mag_stamps_ns=stamps.copy(),
        mag=mag, q_true=q_true, omega_true=omega, gyro_bias=bias,
        accel_bias=np.zeros((n, 3)), g=SEED_G.copy(), m=SEED_M.copy(),
        noise={'gyro': gyro_std, 'accel': accel_std, 'mag': mag_std},
        position=np.zeros((n, 3)),
        params={'substeps': int(substeps) if truth == 'substeps' else None,
                'rate_profile': 'estimator.simulate.seed_rate', 'mag_rate_hz': 50.0})


# AUV scenario parameters: waves (roll, pitch: amplitude rad, period s, phase rad).
AUV_ROLL_WAVES = ((math.radians(4.0), 7.3, 0.3), (math.radians(1.5), 4.9, 1.7),
                  (math.radians(0.8), 11.0, 4.0))
AUV_PITCH_WAVES = ((math.radians(2.5), 8.6, 2.1), (math.radians(1.0), 5.6, 0.4))
AUV_YAW_WAVES = ((math.radians(1.0), 9.7, 0.9),)
# Turns: (start s, end s, yaw change rad); heading starts at 30 deg (NED: east of north).
AUV_YAW0 = math.radians(30.0)
AUV_TURNS = ((20.0, 50.0, math.radians(45.0)), (70.0, 100.0, math.radians(-70.0)))
# Surge speed changes: (start s, end s, speed change m/s); starts at rest.
AUV_SURGE = ((2.0, 8.0, 1.5), (55.0, 60.0, -1.0), (90.0, 95.0, 1.2))
# Heave (world vertical, down positive): (amplitude m, period s, phase rad).
AUV_HEAVE = ((0.25, 7.3, 1.1), (0.1, 4.9, 0.2))
AUV_GRAVITY = 9.81
AUV_DIP = math.radians(60.0)
AUV_FIELD = 48e-6  # T
AUV_IMU_RATE = 100.0
AUV_MAG_RATE = 25.0
AUV_MAG_OFFSET_NS = 7_000_000  # the magnetometer's clock is 7 ms after the IMU's
# MEMS-grade sensors (per-sample std at the sample rates above).
AUV_GYRO_STD = 2.5e-3  # rad/s (~0.014 deg/s/sqrt(Hz) at 100 Hz)
AUV_ACCEL_STD = 0.02  # m/s^2 (~0.2 mg/sqrt(Hz) at 100 Hz)
AUV_MAG_STD = 0.4e-6  # T
AUV_GYRO_BIAS0 = np.array([0.0040, -0.0030, 0.0025])  # rad/s (~0.2 deg/s)
AUV_GYRO_BIAS_WALK = 2.0e-5  # rad/s/sqrt(s)
AUV_ACCEL_BIAS = np.array([0.04, -0.03, 0.05])  # m/s^2


def _waves(t, waves):
    """Return sum of ``A sin(2 pi t / T + p)`` and its first and second time derivatives."""
    x = np.zeros_like(t)
    dx = np.zeros_like(t)
    ddx = np.zeros_like(t)
    for amp, period, phase in waves:
        om = 2.0 * math.pi / period
        x += amp * np.sin(om * t + phase)
        dx += amp * om * np.cos(om * t + phase)
        ddx -= amp * om * om * np.sin(om * t + phase)
    return x, dx, ddx


def _steps(t, steps, base=0.0):
    """Return a sum of smooth steps (quintic) and its time derivative."""
    x = np.full_like(t, base)
    dx = np.zeros_like(t)
    for start, end, change in steps:
        s, ds = _smoothstep((t - start) / (end - start))
        x += change * s
        dx += change * ds / (end - start)
    return x, dx


def auv_motion(t):
    """Return the AUV's true motion at times ``t`` (s from the start).

    :returns: dict with ``roll``, ``pitch``, ``yaw`` (rad, REP 103 fixed-axis x-y-z, i.e. the
        usual aerospace Z-Y-X Euler angles in NED), ``omega`` (N, 3) body rate in rad/s,
        ``a_world`` (N, 3) linear acceleration in the NED world in m/s^2, ``v_world`` (N, 3)
        velocity in m/s, ``heave`` (N,) vertical displacement in m (down positive).
    """
    t = np.asarray(t, dtype=float)
    roll, droll, _ = _waves(t, AUV_ROLL_WAVES)
    pitch, dpitch, _ = _waves(t, AUV_PITCH_WAVES)
    yw, dyw, _ = _waves(t, AUV_YAW_WAVES)
    turn, dturn = _steps(t, AUV_TURNS, base=AUV_YAW0)
    yaw, dyaw = turn + yw, dturn + dyw
    # Body rates from Z-Y-X Euler angle rates.
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    omega = np.stack([droll - dyaw * sp,
                      dpitch * cr + dyaw * sr * cp,
                      -dpitch * sr + dyaw * cr * cp], axis=-1)
    # Surge along body x; its world velocity is R_body_to_world [u, 0, 0].
    u, du = _steps(t, AUV_SURGE)
    q = qm.from_euler(roll, pitch, yaw)
    r_bw = np.swapaxes(qm.rotation_matrix(q), -1, -2)
    a_body = np.stack([du, u * omega[:, 2], -u * omega[:, 1]], axis=-1)  # u' e_x + w x u e_x
    a_world = np.einsum('nij,nj->ni', r_bw, a_body)
    v_world = r_bw[:, :, 0] * u[:, None]
    heave, dheave, ddheave = _waves(t, AUV_HEAVE)
    a_world[:, 2] += ddheave
    v_world[:, 2] += dheave
    return {'roll': roll, 'pitch': pitch, 'yaw': yaw, 'q': q, 'omega': omega,
            'a_world': a_world, 'v_world': v_world, 'heave': heave}


def auv_scenario(seed=0, duration=120.0):
    """Return the AUV scenario: waves, slow turns and surge in a NED world.

    Motion (``auv_motion``): roll of a few degrees (sum of sinusoids, periods 4.9-11 s, about
    4 deg main amplitude), pitch about 2.5 deg (periods 5.6-8.6 s), heading starting at 30 deg
    with a +45 deg turn over 20-50 s and a -70 deg turn over 70-100 s (plus 1 deg of yaw
    sway), surge from rest to 1.5 m/s over 2-8 s, down to 0.5 m/s over 55-60 s and up to
    1.7 m/s over 90-95 s (peak accelerations 0.47, 0.38 and 0.45 m/s^2), heave of 0.25 m and 0.1 m
    (periods 7.3 and 4.9 s). Sensors: 100 Hz IMU; 25 Hz magnetometer stamped 7 ms after
    every fourth IMU sample; specific force ``f = C(q) (a_world + g)`` with ``g = [0, 0,
    -9.81]`` (NED: at rest the accelerometer reads +9.81 on the up axis); field 48 uT with a
    dip of 60 deg (NED ``m = 48 [cos 60, 0, sin 60]`` uT, no declination); white noise gyro
    2.5e-3 rad/s, accelerometer 0.02 m/s^2, magnetometer 0.4 uT per axis; gyro bias
    ``[4.0, -3.0, 2.5] mrad/s`` with a random walk of 2e-5 rad/s/sqrt(s); accelerometer bias
    ``[0.04, -0.03, 0.05] m/s^2``. Truth is analytic (Euler angles in closed form).

    :param seed: seed of ``numpy.random.default_rng`` for noise and bias walk.
    :param duration: length in s (the turns and surge steps above are for 120 s).
    """
    duration = float(duration)
    if not duration >= 1.0:
        raise ValueError(f'duration must be >= 1 s, got {duration!r}')
    dt = 1.0 / AUV_IMU_RATE
    n = int(round(duration * AUV_IMU_RATE))
    step_ns = int(round(1e9 / AUV_IMU_RATE))
    stamps = T0_NS + np.arange(n, dtype=np.int64) * step_ns
    t = np.arange(n) * dt
    mot = auv_motion(t)
    mag_step_ns = int(round(1e9 / AUV_MAG_RATE))
    n_mag = int((stamps[-1] - T0_NS - AUV_MAG_OFFSET_NS) // mag_step_ns) + 1
    mag_stamps = T0_NS + AUV_MAG_OFFSET_NS + np.arange(n_mag, dtype=np.int64) * mag_step_ns
    t_mag = (mag_stamps - T0_NS) * 1e-9
    q_mag = auv_motion(t_mag)['q']
    g = np.array([0.0, 0.0, -AUV_GRAVITY])
    m = AUV_FIELD * np.array([math.cos(AUV_DIP), 0.0, math.sin(AUV_DIP)])
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(0.0, AUV_GYRO_BIAS_WALK * math.sqrt(dt), size=(n, 3)), axis=0)
    walk -= walk[0]
    gyro_bias = AUV_GYRO_BIAS0 + walk
    accel_bias = np.broadcast_to(AUV_ACCEL_BIAS, (n, 3)).copy()
    c = qm.rotation_matrix(mot['q'])
    gyro = mot['omega'] + gyro_bias + rng.normal(0.0, AUV_GYRO_STD, size=(n, 3))
    accel = (np.einsum('nij,nj->ni', c, mot['a_world'] + g) + accel_bias
             + rng.normal(0.0, AUV_ACCEL_STD, size=(n, 3)))
    mag = qm.rotation_matrix(q_mag) @ m + rng.normal(0.0, AUV_MAG_STD, size=(n_mag, 3))
    # Position: trapezoidal integral of the horizontal velocity; heave in closed form.
    pos = np.zeros((n, 3))
    pos[1:, :2] = np.cumsum(0.5 * (mot['v_world'][1:, :2] + mot['v_world'][:-1, :2]) * dt,
                            axis=0)
    pos[:, 2] = 5.0 + mot['heave']  # 5 m deep
    return Scenario(
        name='auv', seed=int(seed), truth_mode='analytic', world_frame='ned',
        description=('AUV at sea, NED world: 100 Hz IMU, 25 Hz magnetometer (own stamps, '
                     '+7 ms), wave roll ~4 deg and pitch ~2.5 deg (periods 5-11 s), turns of '
                     '+45 deg (20-50 s) and -70 deg (70-100 s), surge 0-1.5-0.5-1.7 m/s, '
                     'heave 0.25 m; MEMS noise, gyro bias with random walk, accelerometer '
                     'bias; field 48 uT, dip 60 deg; analytic truth.'),
        dt=dt, stamps_ns=stamps, gyro=gyro, accel=accel, mag_stamps_ns=mag_stamps, mag=mag,
        q_true=mot['q'], omega_true=mot['omega'], gyro_bias=gyro_bias, accel_bias=accel_bias,
        g=g, m=m,
        noise={'gyro': AUV_GYRO_STD, 'accel': AUV_ACCEL_STD, 'mag': AUV_MAG_STD,
               'gyro_bias_walk': AUV_GYRO_BIAS_WALK},
        position=pos,
        params={'duration_s': duration, 'imu_rate_hz': AUV_IMU_RATE,
                'mag_rate_hz': AUV_MAG_RATE, 'mag_offset_ns': AUV_MAG_OFFSET_NS,
                'dip_deg': 60.0, 'field_t': AUV_FIELD, 'gravity': AUV_GRAVITY,
                'accel_bias': AUV_ACCEL_BIAS.tolist(), 'gyro_bias0': AUV_GYRO_BIAS0.tolist()})


# --- hull scenarios: a rotating body and magnetic disturbances of a hull ----------------------

TURNTABLE_RATE = 100.0  # Hz, IMU and magnetometer on the same stamps
TURNTABLE_DIP = math.radians(60.0)
TURNTABLE_FIELD = 48e-6  # T
TURNTABLE_SPIN = math.radians(40.0)  # rad/s about body z on the plateau
TURNTABLE_WOBBLE = ((math.radians(15.0), 0.13), (math.radians(12.0), 0.07))  # x, y: rad/s, Hz
TURNTABLE_SPEED = 0.5  # m/s along world x (for a magnet passed by)
TURNTABLE_GYRO_STD = 1.0e-3  # rad/s
TURNTABLE_ACCEL_STD = 0.02  # m/s^2
TURNTABLE_MAG_STD = 0.2e-6  # T
TURNTABLE_GYRO_BIAS = np.array([2.0e-3, -1.5e-3, 1.0e-3])  # rad/s
HULL_DISTURBANCES = ('attached_magnet', 'thruster', 'passing_magnet', 'field_change', 'spike')
MU0_4PI = 1e-7  # mu_0 / (4 pi), T m / A


def turntable_rate(t):
    """Return the body rate of the turntable scenario at times ``t`` (rad/s, body axes).

    Still for 5 s, then (smoothstep over 5-7 s) a spin of 40 deg/s about body z with a wobble
    about x and y (15 deg/s at 0.13 Hz and 12 deg/s at 0.07 Hz): always above VQF's 20 deg/s
    of rotation for a new field.
    """
    t = np.asarray(t, dtype=float)
    env, _ = _smoothstep((t - 5.0) / 2.0)
    w = np.zeros(t.shape + (3,))
    for axis, (amp, freq) in enumerate(TURNTABLE_WOBBLE):
        w[..., axis] = amp * np.sin(2.0 * math.pi * freq * (t - 5.0))
    w[..., 2] = TURNTABLE_SPIN
    return env[..., None] * w


def turntable_speed(t, duration):
    """Return the turntable's speed along world x at times ``t`` (m/s) in a run of ``duration``.

    0 for 5 s, 0.5 m/s from 7 s (smoothstep), 0.25 m/s from 55 % of the run (over 5 % of
    it), 0 from 85 % (over 5 %): the steady thrust of a quadratic drag is then 1, 1/4 and 0.
    """
    t = np.asarray(t, dtype=float)
    start, _ = _smoothstep((t - 5.0) / 2.0)
    slow, _ = _smoothstep((t - 0.5 * duration) / (0.05 * duration))
    stop, _ = _smoothstep((t - 0.8 * duration) / (0.05 * duration))
    return TURNTABLE_SPEED * (start - 0.5 * slow - 0.5 * stop)


def turntable_scenario(seed=0, duration=90.0):
    """Return a body that keeps turning (ENU world): the base of the hull disturbances.

    100 Hz IMU and magnetometer on the same stamps; rate ``turntable_rate``; no linear
    acceleration; moves along world x from the origin as ``turntable_speed`` (so that a magnet
    fixed in the world is passed by, and a thrust follows the speed); field 48 uT, dip 60 deg
    (ENU ``m = 48 [0, cos 60, -sin 60]`` uT); white noise gyro 1e-3 rad/s, accelerometer
    0.02 m/s^2, magnetometer 0.2 uT; gyro bias ``[2, -1.5, 1] mrad/s``. Truth by fine
    integration (``integrate_substeps``).

    :param seed: seed of ``numpy.random.default_rng`` for the noise.
    :param duration: length in s (>= 10).
    """
    duration = float(duration)
    if not duration >= 10.0:
        raise ValueError(f'duration must be >= 10 s, got {duration!r}')
    dt = 1.0 / TURNTABLE_RATE
    n = int(round(duration * TURNTABLE_RATE))
    stamps = T0_NS + np.arange(n, dtype=np.int64) * int(round(1e9 * dt))
    t = np.arange(n) * dt
    omega = turntable_rate(t)
    q_true = integrate_substeps(turntable_rate, t, substeps=10)
    g = np.array([0.0, 0.0, AUV_GRAVITY])
    m = TURNTABLE_FIELD * np.array([0.0, math.cos(TURNTABLE_DIP), -math.sin(TURNTABLE_DIP)])
    rng = np.random.default_rng(seed)
    c = qm.rotation_matrix(q_true)
    bias = np.broadcast_to(TURNTABLE_GYRO_BIAS, (n, 3)).copy()
    gyro = omega + bias + rng.normal(0.0, TURNTABLE_GYRO_STD, size=(n, 3))
    accel = c @ g + rng.normal(0.0, TURNTABLE_ACCEL_STD, size=(n, 3))
    mag = c @ m + rng.normal(0.0, TURNTABLE_MAG_STD, size=(n, 3))
    speed = turntable_speed(t, duration)
    position = np.zeros((n, 3))
    position[1:, 0] = np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)
    return Scenario(
        name='turntable', seed=int(seed), truth_mode='substeps', world_frame='enu',
        description=('A body that keeps turning, ENU world: 100 Hz IMU and magnetometer, still '
                     '0-5 s, then 40 deg/s about body z with a wobble of 12-15 deg/s about x '
                     'and y, moving along x at up to 0.5 m/s; field 48 uT, dip 60 deg.'),
        dt=dt, stamps_ns=stamps, gyro=gyro, accel=accel, mag_stamps_ns=stamps.copy(),
        mag=mag, q_true=q_true, omega_true=omega, gyro_bias=bias,
        accel_bias=np.zeros((n, 3)), g=g, m=m,
        noise={'gyro': TURNTABLE_GYRO_STD, 'accel': TURNTABLE_ACCEL_STD,
               'mag': TURNTABLE_MAG_STD},
        position=position, params={'duration_s': duration, 'rate_hz': TURNTABLE_RATE,
                                   'dip_deg': 60.0, 'field_t': TURNTABLE_FIELD})


def _mag_rows(scenario, start_s, end_s):
    """Return the bool (M,) of the magnetometer samples with ``start_s <= t < end_s``."""
    t = (scenario.mag_stamps_ns - scenario.stamps_ns[0]) * 1e-9
    if not end_s > start_s:
        raise ValueError(f'the disturbance must end after it starts, got {start_s}..{end_s} s')
    return (t >= start_s) & (t < end_s)


def _mag_attitudes(scenario):
    """Return ``C(q)`` (M, 3, 3) and the row of the IMU sample nearest each magnetometer one."""
    k = np.clip(np.searchsorted(scenario.stamps_ns, scenario.mag_stamps_ns), 0,
                len(scenario.stamps_ns) - 1)
    return qm.rotation_matrix(scenario.q_true[k]), k


def _disturbed(scenario, mag, what, params):
    """Return a copy of ``scenario`` with the field ``mag`` and ``what`` noted."""
    p = dict(scenario.params)
    p.setdefault('hull', []).append(params)
    return replace(scenario, mag=mag, description=f'{scenario.description} Hull: {what}.',
                   params=p)


def attached_magnet(scenario, start_s, end_s, offset_t=(60e-6, -40e-6, 30e-6),
                    soft_iron=((0.15, 0.05, 0.0), (0.05, -0.1, 0.02), (0.0, 0.02, 0.1))):
    """Return a copy with a magnet attached to the body from ``start_s`` to ``end_s``.

    Hard and soft iron that turn with the body: ``y <- (I + S) y + h`` on those samples (body
    axes), so the strength and dip of the field change with the orientation.

    :param offset_t: ``h`` (3,), T, body; ``soft_iron``: ``S`` (3, 3).
    """
    rows = _mag_rows(scenario, start_s, end_s)
    a = np.eye(3) + np.asarray(soft_iron, dtype=float)
    mag = scenario.mag.copy()
    mag[rows] = mag[rows] @ a.T + np.asarray(offset_t, dtype=float)
    return _disturbed(scenario, mag, f'magnet attached {start_s:g}-{end_s:g} s',
                      {'kind': 'attached_magnet', 'start_s': start_s, 'end_s': end_s,
                       'offset_t': list(offset_t), 'soft_iron': np.asarray(soft_iron).tolist()})


def thruster_currents(scenario, gain_t=(8e-6, 15e-6, -25e-6), thrust=None):
    """Return a copy with a body-fixed offset proportional to the thrust (motor currents).

    ``y <- y + thrust(t) h`` with ``thrust`` in [0, 1]: given per magnetometer sample, or the
    steady thrust that balances a quadratic drag, ``(v / v_max)^2`` of the horizontal speed
    from ``scenario.position``.

    :param gain_t: ``h`` (3,), T at full thrust, body.
    :param thrust: (M,) or None.
    """
    if thrust is None:
        v = np.linalg.norm(np.gradient(scenario.position[:, :2], scenario.dt, axis=0), axis=1)
        _, k = _mag_attitudes(scenario)
        vmax = float(np.max(v))
        thrust = (v[k] / vmax) ** 2 if vmax > 0.0 else np.zeros(len(k))
    thrust = np.asarray(thrust, dtype=float)
    if thrust.shape != (len(scenario.mag),):
        raise ValueError(f'thrust must have shape ({len(scenario.mag)},), got {thrust.shape}')
    mag = scenario.mag + thrust[:, None] * np.asarray(gain_t, dtype=float)
    return _disturbed(scenario, mag, 'thruster currents',
                      {'kind': 'thruster', 'gain_t': list(gain_t)})


def passing_magnet(scenario, where_m, moment_am2=(0.0, 0.0, 20.0)):
    """Return a copy with the field of a magnet fixed in the world added (a dipole).

    ``B = mu0 / (4 pi) (3 (mu . u) u - mu) / r^3`` with ``r`` from the magnet to the body
    (``scenario.position``), rotated into the body axes.

    :param where_m: the magnet's position (3,), m, world; ``moment_am2``: ``mu`` (3,), A m^2.
    """
    c, k = _mag_attitudes(scenario)
    r = scenario.position[k] - np.asarray(where_m, dtype=float)
    dist = np.linalg.norm(r, axis=1)[:, None]
    u = r / dist
    mu = np.asarray(moment_am2, dtype=float)
    b = MU0_4PI * (3.0 * (u @ mu)[:, None] * u - mu) / dist ** 3
    mag = scenario.mag + np.einsum('nij,nj->ni', c, b)
    return _disturbed(scenario, mag, f'magnet passed by at {list(where_m)} m',
                      {'kind': 'passing_magnet', 'where_m': list(where_m),
                       'moment_am2': list(moment_am2)})


def field_change(scenario, at_s, new_field_t):
    """Return a copy whose ambient field (fixed in the world) is ``new_field_t`` from ``at_s``.

    The samples keep their noise: ``y <- y + C(q) (m_new - m)``.

    :param new_field_t: the new field (3,), T, world.
    """
    rows = _mag_rows(scenario, at_s, math.inf)
    c, _ = _mag_attitudes(scenario)
    d = np.asarray(new_field_t, dtype=float) - scenario.m
    mag = scenario.mag.copy()
    mag[rows] += np.einsum('nij,j->ni', c[rows], d)
    return _disturbed(scenario, mag, f'ambient field changed at {at_s:g} s',
                      {'kind': 'field_change', 'at_s': at_s,
                       'new_field_t': list(new_field_t)})


def mag_spike(scenario, at_s, duration_s=0.5, factor=20.0, axis=0):
    """Return a copy with ``factor`` times the field strength on one axis for ``duration_s``.

    :param axis: 0, 1 or 2 (body axis).
    """
    rows = _mag_rows(scenario, at_s, at_s + duration_s)
    mag = scenario.mag.copy()
    mag[rows, axis] = factor * float(np.linalg.norm(scenario.m))
    return _disturbed(scenario, mag, f'{factor:g}x spike on axis {axis} at {at_s:g} s',
                      {'kind': 'spike', 'at_s': at_s, 'duration_s': duration_s,
                       'factor': factor, 'axis': axis})


def hull_disturbance(scenario, kind):
    """Return ``scenario`` with one hull disturbance at times relative to its length.

    ``attached_magnet`` over 30-60 % of the run, ``thruster`` (the whole run),
    ``passing_magnet`` 0.6 m beside the track at 40 % of it (a 20 A m^2 dipole: up to
    about 9 uT), ``field_change`` from 30 % of it
    (to 30 uT with a dip of 45 deg), ``spike`` (20x, 0.5 s) at 50 %.

    :param kind: one of ``HULL_DISTURBANCES``.
    """
    span = (scenario.stamps_ns[-1] - scenario.stamps_ns[0]) * 1e-9
    if kind == 'attached_magnet':
        return attached_magnet(scenario, 0.3 * span, 0.6 * span)
    if kind == 'thruster':
        return thruster_currents(scenario)
    if kind == 'passing_magnet':
        k = int(0.4 * (len(scenario.position) - 1))
        return passing_magnet(scenario, scenario.position[k] + np.array([0.0, 0.6, 0.0]))
    if kind == 'field_change':
        up = scenario.g / np.linalg.norm(scenario.g)
        horizontal = scenario.m - (scenario.m @ up) * up
        north = horizontal / np.linalg.norm(horizontal)
        dip = math.radians(45.0)
        return field_change(scenario, 0.3 * span,
                            30e-6 * (math.cos(dip) * north - math.sin(dip) * up))
    if kind == 'spike':
        return mag_spike(scenario, 0.5 * span)
    raise ValueError(f'hull disturbance must be one of {", ".join(HULL_DISTURBANCES)}, '
                     f'got {kind!r}')


SCENARIOS = {'seed': seed_scenario, 'auv': auv_scenario, 'turntable': turntable_scenario}


# --- a messy copy: the faults of a real recording ---------------------------------------------

# The faults ``messy_copy`` puts in, each ``MESSY_COUNT`` times (the spike once).
MESSY_FAULTS = ('imu_nan_gyro', 'imu_inf_accel', 'zero_accel', 'zero_stamp', 'duplicate_stamp',
                'backward_stamp', 'mag_nan')
MESSY_COUNT = 3
# A backward stamp repeats the sample this many IMU periods before the one it follows.
MESSY_BACKWARD_STEPS = 5
# The magnetometer spike: the sample scaled by this (a magnet brought past the sensor).
MESSY_SPIKE_FACTOR = 5.0


@dataclass
class MessyRecording:
    """A scenario with faults, in the order its messages arrive (``messy_copy``).

    :param scenario: the messy ``Scenario``: its IMU rows in arrival order (zero, repeated
        and backward stamps included, the dropout removed); its ground truth is valid only
        where ``gt_valid``.
    :param clean: the scenario it was made from.
    :param gt_valid: (N,) bool: the row is an original sample with its own stamp (False for
        an inserted repeat and a zero stamp).
    :param arrival_ns: (N,) int64 the time each IMU row arrives (its original stamp; an
        inserted row arrives right after the one it follows).
    :param source: (N,) int index of each IMU row in ``clean``.
    :param mag_source: (M,) int index of each magnetometer row in ``clean``.
    :param faults: ``{fault: [time after the start, s]}`` and ``dropout`` (start, end) s.
    """

    scenario: Scenario
    clean: Scenario
    gt_valid: np.ndarray
    arrival_ns: np.ndarray
    source: np.ndarray
    mag_source: np.ndarray
    faults: dict

    def events(self):
        """Return ``[(arrival ns, kind, message)]`` in arrival order (``arrival_events``)."""
        return arrival_events(self.scenario, self.arrival_ns)


def scenario_events(scenario):
    """Return a scenario's samples as the kernel's ``Events``, by stamp, IMU first (as the core).

    :param scenario: a ``Scenario``.
    """
    from estimator.filter import layout
    from estimator.filter.kernel import Events

    s = scenario
    n, m = len(s.stamps_ns), len(s.mag_stamps_ns)
    kinds = np.concatenate([np.full(n, layout.IMU), np.full(m, layout.MAG)])
    stamps = np.concatenate([s.stamps_ns, s.mag_stamps_ns])
    values = np.zeros((n + m, 6))
    values[:n, 0:3], values[:n, 3:6], values[n:, 0:3] = s.gyro, s.accel, s.mag
    order = np.lexsort((kinds, stamps))
    return Events.from_arrays(kinds[order], stamps[order], values[order])


def arrival_events(scenario, arrival_ns=None):
    """Return a scenario's messages ``[(arrival ns, kind, message)]`` in arrival order.

    Kind 0 is IMU, 1 magnetometer; the messages are ``estimator.bag`` (rosbags) ``Imu`` /
    ``MagneticField`` objects, as a driver would deliver them: what ``EstimatorCore`` (or the
    node) sees live. A magnetometer sample arrives at its stamp; of an IMU row and a
    magnetometer sample arriving together the IMU row comes first.

    :param scenario: a ``Scenario``.
    :param arrival_ns: (N,) int64 arrival time of each IMU row (default: its stamp).
    """
    s = scenario
    arrival = s.stamps_ns if arrival_ns is None else arrival_ns
    evs = [(int(a), 0, i) for i, a in enumerate(arrival)]
    evs += [(int(t), 1, k) for k, t in enumerate(s.mag_stamps_ns)]
    evs.sort(key=lambda e: (e[0], e[1], e[2]))  # stable for the rows of one arrival
    return [(a, kind, bagio.imu_msg(int(s.stamps_ns[i]), IMU_FRAME, s.gyro[i], s.accel[i])
             if kind == 0 else bagio.mag_msg(int(s.mag_stamps_ns[i]), IMU_FRAME, s.mag[i]))
            for a, kind, i in evs]


def messy_copy(scenario, seed=0, dropout_start_s=None, dropout_s=2.0, count=MESSY_COUNT):
    """Return a ``MessyRecording``: ``scenario`` with the faults of a real recording.

    Faults (each ``count`` times, at random times of ``numpy.random.default_rng(seed)`` from
    5 s on and away from the dropout): a NaN gyro component, an Inf accelerometer
    component, an all-zero accelerometer, a zero stamp, a repeated sample (same stamp), a
    backward stamp (the sample of ``MESSY_BACKWARD_STEPS`` periods before, again), a NaN
    magnetometer sample; once: a magnetometer spike (the sample times
    ``MESSY_SPIKE_FACTOR``); and a dropout of ``dropout_s`` s of both sensors (IMU and
    magnetometer, a driver that stalls) starting at ``dropout_start_s`` (default: 30 % into
    the recording).

    :param scenario: a ``Scenario`` (``seed_scenario``, ``auv_scenario``).
    :param seed: seed of the fault times.
    :param dropout_start_s: start of the dropout, s after the first sample; None: 30 %.
    :param dropout_s: length of the dropout, s (0: none).
    :param count: how many of each fault.
    :raises ValueError: when the recording is too short for the faults.
    """
    s = scenario
    t = (s.stamps_ns - s.stamps_ns[0]) * 1e-9
    t_mag = (s.mag_stamps_ns - s.stamps_ns[0]) * 1e-9
    duration = float(t[-1])
    d0 = 0.3 * duration if dropout_start_s is None else float(dropout_start_s)
    d1 = d0 + float(dropout_s)
    if not (dropout_s >= 0 and 0.0 <= d0 and d1 < duration) or count < 0:
        raise ValueError(f'the dropout {d0:g}-{d1:g} s must lie inside the {duration:g}-s '
                         'recording (and count >= 0)')
    rng = np.random.default_rng(seed)
    keep = ~((t >= d0) & (t < d1))
    allowed = np.flatnonzero(keep & (t >= 5.0) & ~((t >= d0 - 1.0) & (t < d1 + 1.0)))
    need = len(MESSY_FAULTS) * count + 1
    if len(allowed) < 4 * need:
        raise ValueError(f'the {duration:g}-s recording is too short for the faults')
    picks = rng.choice(allowed, size=need, replace=False)
    at = {f: np.sort(picks[i * count:(i + 1) * count]) for i, f in enumerate(MESSY_FAULTS)}
    gyro, accel, stamps = s.gyro.copy(), s.accel.copy(), s.stamps_ns.copy()
    axes = rng.integers(0, 3, size=(2, count))
    gyro[at['imu_nan_gyro'], axes[0]] = np.nan
    accel[at['imu_inf_accel'], axes[1]] = np.inf
    accel[at['zero_accel']] = 0.0
    stamps[at['zero_stamp']] = 0
    # Rows in arrival order: the kept samples, each repeat after the sample it repeats, each
    # backward one after the sample it follows.
    extra = {int(r): [int(r)] for r in at['duplicate_stamp']}
    for r in at['backward_stamp']:
        extra.setdefault(int(r), []).append(int(r) - MESSY_BACKWARD_STEPS)
    rows, valid, arrive = [], [], []
    for r in np.flatnonzero(keep).tolist():
        rows.append(r)
        valid.append(stamps[r] != 0)
        arrive.append(s.stamps_ns[r])
        for e in extra.get(r, ()):
            rows.append(e)
            valid.append(False)
            arrive.append(s.stamps_ns[r])
    rows = np.asarray(rows)
    mag_keep = np.flatnonzero(~((t_mag >= d0) & (t_mag < d1)))
    mag = s.mag[mag_keep].copy()
    tk = t_mag[mag_keep]
    mag_ok = np.flatnonzero((tk >= 5.0) & ~((tk >= d0 - 1.0) & (tk < d1 + 1.0)))
    bad_mag = rng.choice(mag_ok, size=count + 1, replace=False)
    mag[bad_mag[:count], rng.integers(0, 3, size=count)] = np.nan
    mag[bad_mag[count]] *= MESSY_SPIKE_FACTOR
    faults = {f: [float(t[r]) for r in at[f]] for f in MESSY_FAULTS if f != 'mag_nan'}
    faults['mag_nan'] = sorted(float(tk[k]) for k in bad_mag[:count])
    faults['mag_spike'] = [float(tk[bad_mag[count]])]
    faults['dropout'] = (d0, d1)
    messy = Scenario(
        name=s.name, seed=s.seed, truth_mode=s.truth_mode, world_frame=s.world_frame,
        description=s.description + f' Messy copy (seed {seed}): ' + ', '.join(
            f'{k} at {v}' for k, v in faults.items()) + '.',
        dt=s.dt, stamps_ns=stamps[rows], gyro=gyro[rows], accel=accel[rows],
        mag_stamps_ns=s.mag_stamps_ns[mag_keep], mag=mag, q_true=s.q_true[rows],
        omega_true=s.omega_true[rows], gyro_bias=s.gyro_bias[rows],
        accel_bias=s.accel_bias[rows], g=s.g, m=s.m, noise=s.noise,
        position=s.position[rows],
        params=dict(s.params, messy_seed=int(seed), messy_faults=faults))
    return MessyRecording(scenario=messy, clean=s, gt_valid=np.asarray(valid, dtype=bool),
                          arrival_ns=np.asarray(arrive, dtype=np.int64), source=rows,
                          mag_source=mag_keep, faults=faults)


# --- static hard and soft iron ---------------------------------------------------------------

def static_iron(scenario, hard_iron=(0.0, 0.0, 0.0), soft_iron=None):
    """Return a copy of ``scenario`` whose magnetometer sees a static hard and soft iron.

    Every sample becomes ``m_raw = W m + h`` (noise included): a distortion fixed to the
    sensor, as iron and magnets mounted on the hull are; the calibration that undoes it
    (``mag_hard_iron`` = h, ``mag_soft_iron`` = W^-1) is what ``estimator calibrate-mag``
    fits, up to a rotation when W is not symmetric. The distortion is written to the
    scenario's ``params`` (``mag_hard_iron_t``, ``mag_soft_iron``).

    :param scenario: a ``Scenario``.
    :param hard_iron: h, (3,) T, sensor axes.
    :param soft_iron: W, 9 row-major values or (3, 3), non-singular; None = identity.
    :raises ValueError: on a wrong shape, non-finite values or a singular W.
    """
    h = np.asarray(hard_iron, dtype=float)
    w = np.eye(3) if soft_iron is None else np.asarray(soft_iron, dtype=float)
    if h.shape != (3,) or w.size != 9:
        raise ValueError(f'the hard iron needs 3 values and the soft iron 9, got {h.size} '
                         f'and {w.size}')
    w = w.reshape(3, 3)
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(w))):
        raise ValueError('the hard and soft iron must be finite')
    if not abs(np.linalg.det(w)) > 1e-9:
        raise ValueError(f'the soft iron must be non-singular, got det {np.linalg.det(w):g}')
    params = dict(scenario.params, mag_hard_iron_t=h.tolist(),
                  mag_soft_iron=w.reshape(9).tolist())
    return replace(scenario, mag=scenario.mag @ w.T + h, params=params,
                   description=scenario.description + ' Magnetometer with a static hard iron '
                   f'{h.tolist()} T and soft iron {w.reshape(9).tolist()} (m_raw = W m + h).')


def add_iron_arguments(parser):
    """Add ``--hard-iron X Y Z`` (uT) and ``--soft-iron`` (9 values) to ``parser``.

    The offset is in microtesla so that negative values read as numbers (``-10``; argparse
    takes ``-1e-5`` for an option).
    """
    parser.add_argument('--hard-iron', type=float, nargs=3, metavar=('X', 'Y', 'Z'),
                        default=None, help='add a static hard-iron offset h (uT, sensor axes) '
                        'to the magnetometer: m_raw = W m + h')
    parser.add_argument('--soft-iron', type=float, nargs=9, metavar='W', default=None,
                        help='distort the magnetometer by the soft-iron matrix W (9 values, '
                             'row-major, non-singular)')


def apply_iron_arguments(scenario, args):
    """Return ``scenario`` with the static iron of ``--hard-iron`` / ``--soft-iron`` (if any)."""
    if args.hard_iron is None and args.soft_iron is None:
        return scenario
    h = (0.0, 0.0, 0.0) if args.hard_iron is None else [v * 1e-6 for v in args.hard_iron]
    return static_iron(scenario, h, args.soft_iron)


# --- bag --------------------------------------------------------------------------------------

def scenario_custom_data(scenario):
    """Return the metadata ``custom_data`` entries (JSON values) describing ``scenario``."""
    s = scenario
    data = {
        'scenario.name': s.name,
        'scenario.seed': s.seed,
        'scenario.truth_mode': s.truth_mode,
        'scenario.world_frame': s.world_frame,
        'scenario.description': s.description,
        'scenario.dt_s': s.dt,
        'scenario.noise_std': s.noise,
        'scenario.gyro_bias_initial': s.gyro_bias[0].tolist(),
        'scenario.accel_bias_initial': s.accel_bias[0].tolist(),
        'scenario.g_world': s.g.tolist(),
        'scenario.m_world_t': s.m.tolist(),
        'scenario.params': s.params,
        'scenario.generator': 'estimator.simulate',
        'scenario.conventions': ('ground truth = orientation of imu_link in world, x y z w; '
                                 'accel = specific force (+g up at rest); gyro rad/s raw '
                                 '(bias not removed); magnetic field T'),
    }
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}


def write_scenario_bag(scenario, path, storage='mcap', overwrite=False, gt_valid=None):
    """Write ``scenario`` as a rosbag2 bag (topics in the module docstring).

    :param scenario: a ``Scenario``.
    :param path: bag folder to create.
    :param storage: ``mcap`` or ``sqlite3``.
    :param overwrite: replace an existing bag.
    :param gt_valid: (N,) bool: write the ground truth of these IMU rows only (None: all;
        ``MessyRecording.gt_valid`` for a messy copy).
    """
    s = scenario
    events = [(int(ts), 0, k) for k, ts in enumerate(s.stamps_ns)]
    events += [(int(ts), 1, k) for k, ts in enumerate(s.mag_stamps_ns)]
    events.sort()
    with bagio.BagWriter(path, storage=storage, custom_data=scenario_custom_data(s),
                         overwrite=overwrite) as w:
        w.add_topic(IMU_TOPIC, bagio.IMU)
        w.add_topic(MAG_TOPIC, bagio.MAG)
        w.add_topic(GT_TOPIC, bagio.POSE)
        for ts, kind, k in events:
            if kind == 0:
                w.write(IMU_TOPIC, ts, bagio.imu_msg(ts, IMU_FRAME, s.gyro[k], s.accel[k]))
                if gt_valid is None or gt_valid[k]:
                    w.write(GT_TOPIC, ts, bagio.pose_msg(ts, WORLD_FRAME_ID, s.q_true[k],
                                                         s.position[k]))
            else:
                w.write(MAG_TOPIC, ts, bagio.mag_msg(ts, IMU_FRAME, s.mag[k]))


# --- command line -----------------------------------------------------------------------------

def add_arguments(parser):
    """Add the ``estimator simulate`` arguments to ``parser``."""
    parser.add_argument('scenario', choices=sorted(SCENARIOS), help='which scenario')
    parser.add_argument('--output', '-o', required=True, metavar='BAG',
                        help='bag folder to write (must not exist unless --overwrite)')
    parser.add_argument('--seed', type=int, default=0, help='noise seed (default 0)')
    parser.add_argument('--truth', choices=TRUTH_MODES, default=None,
                        help='seed scenario only: how truth is integrated (default substeps)')
    parser.add_argument('--substeps', type=int, default=20,
                        help='seed scenario, substeps truth: parts per sample (default 20)')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='length in s (default: seed 200, auv 120)')
    parser.add_argument('--storage', choices=sorted(bagio.STORAGES), default='mcap',
                        help='rosbag2 storage (default mcap)')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag')
    add_iron_arguments(parser)
    parser.add_argument('--disturbance', action='append', choices=HULL_DISTURBANCES,
                        default=[], help='add a magnetic hull disturbance (may be repeated): '
                        'attached_magnet (30-60 %% of the run), thruster (offset proportional '
                        'to the thrust), passing_magnet (at 40 %%), field_change (ambient field '
                        'from 30 %%), spike (20x for 0.5 s at 50 %%)')


def run(args):
    """Simulate the scenario and write its bag; return the exit code."""
    try:
        if args.scenario == 'seed':
            sc = seed_scenario(seed=args.seed, truth=args.truth or 'substeps',
                               substeps=args.substeps, duration=args.duration)
        else:
            if args.truth is not None:
                raise ValueError('--truth applies to the seed scenario only (auv truth is '
                                 'analytic, turntable truth is integrated finely)')
            default = 120.0 if args.scenario == 'auv' else 90.0
            sc = SCENARIOS[args.scenario](
                seed=args.seed, duration=default if args.duration is None else args.duration)
        for kind in args.disturbance:
            sc = hull_disturbance(sc, kind)
        sc = apply_iron_arguments(sc, args)
        write_scenario_bag(sc, args.output, storage=args.storage, overwrite=args.overwrite)
    except ValueError as err:
        print(f'estimator simulate: {err}', file=sys.stderr)
        return 2
    print(f'wrote {args.output}: {sc.name} scenario, seed {sc.seed}, truth {sc.truth_mode}, '
          f'{len(sc.stamps_ns)} IMU and {len(sc.mag_stamps_ns)} magnetometer samples, '
          f'{(sc.stamps_ns[-1] - sc.stamps_ns[0]) * 1e-9:.2f} s')
    return 0
