"""Fit a hard- and soft-iron magnetometer calibration to a recording with rotations.

Reads the magnetometer samples of a bag (``--topic``, default ``/imu/mag``; tesla, sensor
axes), fits an ellipsoid to them (least squares on the general quadric) and writes the ROS
parameters ``mag_hard_iron`` (the centre b, T) and ``mag_soft_iron`` (S, symmetric positive
definite, determinant 1) with which the node, ``estimator replay`` and ``estimator tune``
calibrate every sample as ``m = S (m_raw - b)``: the calibrated samples then lie on a sphere
whose radius is the fitted field strength (the ellipsoid's mean radius, (product of its
semi-axes)^(1/3)).

The report gives the residual (RMS of the calibrated norm minus the field strength, T and % of
it), the condition number of the fit (of the normalised design matrix: large when the samples
do not pin the quadric down) and of S (the ellipsoid's longest / shortest axis), and the
coverage: the fraction of ``COVERAGE_BINS`` directions (a Fibonacci sphere) that hold at least
``COVERAGE_MIN_SAMPLES`` samples, seen from the centre of a sphere fitted to them. A recording
is refused when it has too few samples, when the fit is ill-conditioned (above
``MAX_FIT_CONDITION``) or not an ellipsoid, when the calibrated norm scatters by more than
``MAX_RESIDUAL`` of the field or the offset exceeds ``MAX_OFFSET_RATIO`` fields (a small
ellipsoid fitted inside the cloud of a recording with too little rotation), or when the
coverage is below ``MIN_COVERAGE`` (it has not turned the sensor through enough of the sphere).
Samples whose calibrated norm is off by more than ``OUTLIER_MADS`` median absolute deviations
(a magnet passing by) are dropped once and the fit repeated.

An ellipsoid fit finds S only up to a rotation: a non-symmetric distortion (the sensor's axes
sheared against each other) leaves a fixed rotation of the field in the calibrated samples,
which the heading then carries. The hard iron must turn with the sensor: a field that changes
with the orientation (a magnet in the room) is not a calibration.

Exit codes: 0 success, 2 bad arguments, an unreadable bag or a refused recording (one line
``estimator calibrate-mag: error: ...`` on stderr).
"""

import math
import sys

import numpy as np

from estimator import bag as bagio
from estimator.interrupt import output_file, write_text
from estimator.params import _yaml_scalar

PROG = 'estimator calibrate-mag'
MAG_TOPIC = '/imu/mag'
# Directions of the coverage: this many bins (nearest of a Fibonacci sphere's points, ~20 deg
# apart); a bin counts as covered with at least COVERAGE_MIN_SAMPLES samples.
COVERAGE_BINS = 100
COVERAGE_MIN_SAMPLES = 3
# The least coverage accepted. Measured on the simulated seed scenario (turns about x, then y,
# then z; a hard and soft iron): turns about one axis cover 27 %, about two 32 % (two conics:
# a one-parameter family of quadrics passes through them, and the fit's offset was 8 uT off),
# about all three 52 % (offset within 0.2 uT); BROAD trial 02 covers 88 %.
MIN_COVERAGE = 0.4
# The largest condition number of the (normalised) design matrix accepted.
MAX_FIT_CONDITION = 1.0e4
# A fit whose calibrated norm scatters by more than this fraction of the field strength (RMS),
# or whose offset exceeds MAX_OFFSET_RATIO times the field strength, found no ellipsoid:
# samples from too small a part of the sphere fit a small ellipsoid inside the data cloud,
# which a healthy sensor's noise (~1 %) and a real hull's iron do not give.
MAX_RESIDUAL = 0.1
MAX_OFFSET_RATIO = 3.0
# The least number of samples (after dropping outliers).
MIN_SAMPLES = 50
# Samples with a calibrated norm this many median absolute deviations off are outliers.
OUTLIER_MADS = 6.0


class CalibrationError(ValueError):
    """A recording that cannot be calibrated (too little rotation, ill-conditioned, ...)."""


def fibonacci_sphere(n=COVERAGE_BINS):
    """Return ``n`` nearly evenly spread unit vectors (a Fibonacci sphere), (n, 3)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def coverage(directions, bins=COVERAGE_BINS, min_samples=COVERAGE_MIN_SAMPLES):
    """Return the fraction of the Fibonacci bins holding at least ``min_samples`` directions.

    :param directions: (N, 3) vectors (normalised here; zero rows are ignored).
    :param bins: number of bins (points of ``fibonacci_sphere``).
    :param min_samples: samples a bin needs to count as covered.
    """
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    norm = np.linalg.norm(d, axis=1)
    d = d[norm > 0.0] / norm[norm > 0.0, None]
    if d.shape[0] == 0:
        return 0.0
    nearest = np.argmax(d @ fibonacci_sphere(bins).T, axis=1)
    counts = np.bincount(nearest, minlength=bins)
    return float(np.mean(counts >= min_samples))


def sphere_centre(mag):
    """Return the centre of the sphere fitted to (N, 3) samples (linear least squares), T.

    ``|m|^2 = 2 c . m + (r^2 - |c|^2)``: the coverage is measured around it, so that it does
    not depend on the soft iron's fit (which can spread the directions of a recording with
    too little rotation over the sphere).
    """
    a = np.column_stack([2.0 * mag, np.ones(mag.shape[0])])
    v, *_ = np.linalg.lstsq(a, np.sum(mag * mag, axis=1), rcond=None)
    return v[:3]


def _sqrtm_spd(a):
    """Return the symmetric positive definite square root of an SPD matrix."""
    w, v = np.linalg.eigh(a)
    return (v * np.sqrt(w)) @ v.T


def _quadric_fit(x):
    """Fit ``x^T A x + 2 g^T x = 1`` to (N, 3) points; return ``(A, g, condition)``."""
    d = np.column_stack([x[:, 0] ** 2, x[:, 1] ** 2, x[:, 2] ** 2, 2 * x[:, 0] * x[:, 1],
                         2 * x[:, 0] * x[:, 2], 2 * x[:, 1] * x[:, 2], 2 * x[:, 0],
                         2 * x[:, 1], 2 * x[:, 2]])
    sv = np.linalg.svd(d, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0.0 else math.inf
    v, *_ = np.linalg.lstsq(d, np.ones(x.shape[0]), rcond=None)
    a = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    return a, v[6:9], cond


class Fit:
    """The result of ``fit_ellipsoid``.

    :param hard_iron: (3,) centre b, T, sensor axes.
    :param soft_iron: (3, 3) S, symmetric positive definite, det 1.
    :param field_strength: the fitted field strength (mean radius), T.
    :param residual_rms: RMS of ``|S (m - b)| - field_strength`` over the samples used, T.
    :param raw_norm_std: std of the raw sample norms, T (what the fit improves on).
    :param fit_condition: condition number of the normalised design matrix.
    :param soft_iron_condition: condition number of S (longest / shortest semi-axis).
    :param coverage: fraction of the direction bins covered (``coverage``, around
        ``sphere_centre``).
    :param samples: samples read; ``used``: samples the fit kept (outliers dropped).
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def calibrate(self, mag):
        """Return ``S (m - b)`` of (N, 3) raw samples, T."""
        return (np.asarray(mag, dtype=float) - self.hard_iron) @ self.soft_iron.T

    def report(self):
        """Return the lines of the fit's report."""
        f = self.field_strength
        return [
            f'samples: {self.samples} read, {self.used} used '
            f'({self.samples - self.used} outliers dropped)',
            f'field strength: {f * 1e6:.3f} uT',
            'hard iron b: ' + ' '.join(f'{v * 1e6:.3f}' for v in self.hard_iron) + ' uT ('
            f'{np.linalg.norm(self.hard_iron) / f * 100:.1f} % of the field)',
            'soft iron S: ' + '; '.join(' '.join(f'{v:.4f}' for v in row)
                                        for row in self.soft_iron),
            f'residual of the calibrated norm: {self.residual_rms * 1e9:.1f} nT RMS '
            f'({self.residual_rms / f * 100:.2f} % of the field; raw norm std '
            f'{self.raw_norm_std / f * 100:.2f} %)',
            f'condition: fit {self.fit_condition:.3g} (max {MAX_FIT_CONDITION:g}), '
            f'S {self.soft_iron_condition:.3g}',
            f'coverage: {self.coverage * 100:.0f} % of {COVERAGE_BINS} directions (min '
            f'{MIN_COVERAGE * 100:.0f} %)',
        ]


def _solve(mag):
    """Fit the ellipsoid to (N, 3) samples; return ``(b, S, strength, fit condition)``."""
    centre = np.mean(mag, axis=0)
    scale = float(np.sqrt(np.mean(np.sum((mag - centre) ** 2, axis=1))))
    a, g, cond = _quadric_fit((mag - centre) / scale)
    if not math.isfinite(cond) or cond > MAX_FIT_CONDITION:
        raise CalibrationError(f'the ellipsoid fit is ill-conditioned (condition {cond:.3g} '
                               f'> {MAX_FIT_CONDITION:g}): rotate the sensor through more '
                               'directions')
    try:
        c = -np.linalg.solve(a, g)
    except np.linalg.LinAlgError:
        raise CalibrationError('the fitted quadric has no centre: not an ellipsoid') from None
    k = 1.0 + float(c @ a @ c)
    m = a / k if k != 0.0 else a * math.nan
    w = np.linalg.eigvalsh(m) if np.all(np.isfinite(m)) else np.array([math.nan])
    if not np.all(w > 0.0):
        raise CalibrationError('the fitted quadric is not an ellipsoid (the samples do not '
                               'lie on a closed surface): rotate the sensor through more '
                               'directions')
    strength = float(np.prod(w) ** (-1.0 / 6.0))  # (product of the semi-axes)^(1/3)
    s = _sqrtm_spd(m) * strength
    s = 0.5 * (s + s.T)  # symmetric to the last bit
    return centre + scale * c, s, strength * scale, cond


def fit_ellipsoid(mag):
    """Fit a hard- and soft-iron calibration to magnetometer samples of a rotated sensor.

    :param mag: (N, 3) raw samples, T, sensor axes (non-finite rows are ignored).
    :returns: a ``Fit``.
    :raises CalibrationError: too few samples, too little coverage, an ill-conditioned fit or
        a quadric that is not an ellipsoid.
    """
    mag = np.asarray(mag, dtype=float).reshape(-1, 3)
    n_read = mag.shape[0]
    mag = mag[np.all(np.isfinite(mag), axis=1)]
    if mag.shape[0] < MIN_SAMPLES:
        raise CalibrationError(f'{mag.shape[0]} finite magnetometer samples; at least '
                               f'{MIN_SAMPLES} are needed')
    if not np.ptp(mag, axis=0).max() > 0.0:
        raise CalibrationError('the magnetometer samples are all equal: no rotation')
    b, s, strength, cond = _solve(mag)
    norm = np.linalg.norm((mag - b) @ s.T, axis=1)
    dev = np.abs(norm - np.median(norm))
    mad = float(np.median(dev))
    keep = dev <= OUTLIER_MADS * 1.4826 * mad if mad > 0.0 else np.ones(len(norm), bool)
    if not np.all(keep) and np.sum(keep) >= MIN_SAMPLES:
        mag = mag[keep]
        b, s, strength, cond = _solve(mag)
    cal = (mag - b) @ s.T
    residual = float(np.sqrt(np.mean((np.linalg.norm(cal, axis=1) - strength) ** 2)))
    if residual > MAX_RESIDUAL * strength or np.linalg.norm(b) > MAX_OFFSET_RATIO * strength:
        raise CalibrationError(
            f'no consistent ellipsoid: the fit (field {strength * 1e6:.3g} uT, offset '
            f'{np.linalg.norm(b) * 1e6:.3g} uT) leaves {residual / strength * 100:.0f} % of '
            f'the field as residual (at most {MAX_RESIDUAL * 100:.0f} %, offset at most '
            f'{MAX_OFFSET_RATIO:g} x the field): the recording has too little rotation or a '
            'field that changes; rotate the sensor about all its axes away from magnets')
    cov = coverage(mag - sphere_centre(mag))
    if cov < MIN_COVERAGE:
        raise CalibrationError(
            f'the recording covers {cov * 100:.0f} % of the directions (at least '
            f'{MIN_COVERAGE * 100:.0f} % are needed): rotate the sensor about all its axes '
            '(full turns about the vertical, on its side and upside down)')
    sv = np.linalg.svd(s, compute_uv=False)
    return Fit(hard_iron=b, soft_iron=s, field_strength=strength,
               residual_rms=residual,
               raw_norm_std=float(np.std(np.linalg.norm(mag, axis=1))),
               fit_condition=cond, soft_iron_condition=float(sv[0] / sv[-1]),
               coverage=cov, samples=n_read, used=mag.shape[0])


def read_mag(path, topic=MAG_TOPIC):
    """Return the (N, 3) magnetometer samples (T) of ``topic`` in the bag ``path``.

    :raises ValueError: when the bag cannot be read or has no such magnetometer topic.
    """
    with bagio.open_reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    if types.get(topic) != bagio.MAG:
        have = ', '.join(t for t, m in sorted(types.items()) if m == bagio.MAG) or 'none'
        raise ValueError(f'{path}: no sensor_msgs/MagneticField topic {topic} (magnetometer '
                         f'topics: {have}); choose one with --topic')
    return bagio.read_topic_arrays(path, [topic])[topic]['mag']


def params_yaml(fit, source=''):
    """Return the ROS parameter file (``/**: ros__parameters:``) of a fit, with its report."""
    lines = [f'# Magnetometer calibration by `estimator calibrate-mag` of {source}'.rstrip()
             if source else '# Magnetometer calibration by `estimator calibrate-mag`',
             '# m = S (m_raw - b) before the filter (node, estimator replay / tune / evaluate).']
    lines += [f'# {line}' for line in fit.report()]
    lines += ['/**:', '  ros__parameters:',
              '    mag_hard_iron: ' + _yaml_scalar([float(v) for v in fit.hard_iron]),
              '    mag_soft_iron: ' + _yaml_scalar([float(v) for v in
                                                    fit.soft_iron.reshape(9)])]
    return '\n'.join(lines) + '\n'


def plot(fit, mag, path):
    """Write the figure of raw and calibrated samples (three projections, norm histogram).

    :param fit: the ``Fit``; ``mag``: (N, 3) raw samples, T; ``path``: the image file.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    mag = np.asarray(mag, dtype=float)
    mag = mag[np.all(np.isfinite(mag), axis=1)]
    cal = fit.calibrate(mag)
    fig, axes = plt.subplots(2, 2, figsize=(10, 9))
    for ax, (i, j) in zip(axes.flat, ((0, 1), (0, 2), (1, 2))):
        ax.plot(mag[:, i] * 1e6, mag[:, j] * 1e6, '.', ms=1.5, alpha=0.5, label='raw')
        ax.plot(cal[:, i] * 1e6, cal[:, j] * 1e6, '.', ms=1.5, alpha=0.5, label='calibrated')
        ax.set_xlabel(f'{"xyz"[i]} [uT]')
        ax.set_ylabel(f'{"xyz"[j]} [uT]')
        ax.set_aspect('equal', adjustable='datalim')
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper right', markerscale=6)
    ax = axes[1, 1]
    ax.hist(np.linalg.norm(mag, axis=1) * 1e6, bins=80, alpha=0.6, label='raw |m|')
    ax.hist(np.linalg.norm(cal, axis=1) * 1e6, bins=80, alpha=0.6, label='calibrated |m|')
    ax.axvline(fit.field_strength * 1e6, color='k', lw=1, label='fitted strength')
    ax.set_xlabel('norm [uT]')
    ax.set_ylabel('samples')
    ax.legend()
    fig.suptitle(f'calibrate-mag: residual {fit.residual_rms / fit.field_strength * 100:.2f} '
                 f'%, coverage {fit.coverage * 100:.0f} %')
    fig.tight_layout()
    with output_file(path, PROG) as tmp:  # complete or absent, also on SIGINT/SIGTERM
        fig.savefig(tmp, dpi=80, format=str(path).rsplit('.', 1)[-1].lower()
                    if '.' in str(path) else 'png')
    plt.close(fig)


def add_arguments(parser):
    """Add the ``estimator calibrate-mag`` arguments to ``parser``."""
    parser.add_argument('input_bag', metavar='BAG',
                        help='rosbag2 bag (MCAP or sqlite3) recorded while rotating the sensor')
    parser.add_argument('--out', '-o', metavar='YAML', default=None,
                        help='write the ROS parameter file here (default: print it)')
    parser.add_argument('--plot', metavar='PNG', default=None,
                        help='write a figure of the raw and calibrated samples')
    parser.add_argument('--topic', default=MAG_TOPIC,
                        help=f'sensor_msgs/MagneticField topic (default {MAG_TOPIC})')


def run(args):
    """Run ``estimator calibrate-mag``; return the exit code."""
    try:
        mag = read_mag(args.input_bag, args.topic)
        fit = fit_ellipsoid(mag)
    except ValueError as err:
        print(f'{PROG}: error: {" ".join(str(err).split())}', file=sys.stderr)
        return 2
    for line in fit.report():
        print(line)
    text = params_yaml(fit, str(args.input_bag))
    if args.out is None:
        sys.stdout.write(text)
    else:
        write_text(args.out, text, PROG)
        print(f'wrote {args.out}')
    if args.plot is not None:
        plot(fit, mag, args.plot)
        print(f'wrote {args.plot}')
    return 0
