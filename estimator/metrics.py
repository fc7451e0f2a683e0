"""Error metrics of attitude estimates: sign-invariant angles, the seed note's raw metric, BROAD.

Quaternions are ``[x, y, z, w]`` (the note's ``[e1, e2, e3, eta]``), each the body's
orientation in the world frame. The error of an estimate is

    q_err = q_est (x) q_true^-1

(Hamilton product, ``quaternion.multiply``). Read as a ROS rotation it satisfies
``R_est = R_err R_true``: a rotation of the world frame, whose axis is in world coordinates.
This is BROAD's error quaternion too. It is split by a swing-twist decomposition about the
world vertical (the z axis of ENU, NWU and NED alike):

* heading part: the twist of ``q_err`` about world z, ``psi = 2 atan2(z, w)`` wrapped to
  ``[-pi, pi]`` (signed: positive = the estimate is turned counter-clockwise about +z);
* inclination part: what remains, ``q_err = q_swing (x) q_twist`` with a horizontal swing
  axis; its angle ``2 acos(sqrt(w^2 + z^2))`` is the same for either order of the factors.

For small errors ``total^2 ~ heading^2 + inclination^2``. All angles are invariant under
``q -> -q`` of either input.
"""

from dataclasses import dataclass
import json
import math
from pathlib import Path

import numpy as np

from estimator import quaternion as qm


@dataclass(frozen=True)
class AngleErrors:
    """Per-sample attitude errors in rad, shape (N,) each."""

    total: np.ndarray
    heading: np.ndarray
    inclination: np.ndarray


@dataclass(frozen=True)
class BroadScore:
    """A trial's score under BROAD's rule.

    :param rmse_deg: RMS of the per-sample error angles in degrees (nan when nothing scored).
    :param n_scored: reference samples inside the movement intervals that had an estimate.
    :param n_missing: reference samples inside the intervals without an estimate of the same
        stamp (never silently dropped: reported here).
    :param heading_offset_deg: the constant heading offset removed (6D mode), else 0.
    """

    rmse_deg: float
    n_scored: int
    n_missing: int
    heading_offset_deg: float = 0.0


def _quats(q, name):
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f'{name} must have shape (N, 4) (x, y, z, w), got {q.shape}')
    # qm.normalize(q) with its norm summed as np.linalg.norm sums four squares (in order):
    # the same floats at a third of the cost; its errors where it would raise.
    sq = q * q
    norm = np.sqrt(((sq[:, 0:1] + sq[:, 1:2]) + sq[:, 2:3]) + sq[:, 3:4])
    if not np.all((norm >= 1e-12) & (norm <= 1e300)):  # zero, huge, not finite: normalize
        return qm.normalize(q)
    return q / norm


def error_quaternion(q_est, q_true):
    """Return ``q_est (x) q_true^-1`` per sample (a world-frame rotation), shape (N, 4).

    :param q_est: estimates x, y, z, w, shape (N, 4) (normalised here).
    :param q_true: truth, shape (N, 4).
    """
    a = _quats(q_est, 'q_est')
    b = _quats(q_true, 'q_true')
    if a.shape != b.shape:
        raise ValueError(f'q_est and q_true must have the same shape, got {a.shape}, {b.shape}')
    # qm.multiply(a, qm.inverse(b)) without re-checking its unit, finite arguments: the same
    # element formulas in the same order (the same floats; test_scoring_fast_paths checks it).
    ax, ay, az, aw = a[:, 0:1], a[:, 1:2], a[:, 2:3], a[:, 3:4]
    bx, by, bz, bw = -b[:, 0:1], -b[:, 1:2], -b[:, 2:3], b[:, 3:4]
    out = np.empty_like(a)
    out[:, 0:1] = aw * bx + bw * ax + (ay * bz - az * by)
    out[:, 1:2] = aw * by + bw * ay + (az * bx - ax * bz)
    out[:, 2:3] = aw * bz + bw * az + (ax * by - ay * bx)
    out[:, 3:4] = aw * bw - ((ax * bx + ay * by) + az * bz)
    return out


def _split(e):
    """Return (total, heading, inclination) angles of error quaternions ``e`` (N, 4)."""
    vec = np.linalg.norm(e[:, :3], axis=1)
    total = 2.0 * np.arctan2(vec, np.abs(e[:, 3]))
    heading = 2.0 * np.arctan2(e[:, 2], e[:, 3])
    heading = (heading + math.pi) % (2.0 * math.pi) - math.pi
    wz = np.hypot(e[:, 3], e[:, 2])
    horiz = np.hypot(e[:, 0], e[:, 1])
    inclination = 2.0 * np.arctan2(horiz, wz)
    return total, heading, inclination


def angle_errors(q_est, q_true):
    """Return the total, heading and inclination errors of estimates, in rad.

    See the module docstring for the definitions. ``total`` is in ``[0, pi]``, ``heading`` in
    ``[-pi, pi]`` (signed), ``inclination`` in ``[0, pi]``.

    :param q_est: estimates x, y, z, w, shape (N, 4), body orientation in world.
    :param q_true: truth, shape (N, 4), same frames.
    :returns: ``AngleErrors``.
    """
    return error_angles(error_quaternion(q_est, q_true))


def error_angles(e):
    """Return ``angle_errors`` from the error quaternions ``e`` (N, 4) of the samples.

    :param e: ``error_quaternion(q_est, q_true)``, shape (N, 4).
    :returns: ``AngleErrors``.
    """
    total, heading, inclination = _split(e)
    return AngleErrors(total=total, heading=heading, inclination=inclination)


def raw_component_mse(q_est, q_true, start=1, truth_sign='as_is'):
    """Return the seed note's metric: per-component MSE of raw quaternions, and its RMSE.

    No sign alignment (a flipped estimate counts as a large error, as in the note's table);
    samples from index ``start`` on (the note skips the first).

    :param q_est: estimates x, y, z, w, shape (N, 4).
    :param q_true: truth, shape (N, 4).
    :param start: first sample index used.
    :param truth_sign: ``as_is`` compares with the truth as given; ``positive`` first negates
        the truth samples whose scalar part is negative (``positive_scalar``). The note's
        sign-flip rows compare a flipped estimate with a truth that its reference code had
        flipped as well (only "a few steps" differ in sign); a continuous truth spends much
        of a multi-turn run with ``w < 0`` and gives a far larger raw error instead.
    :returns: ``(mse, rmse)``: ``mse`` shape (4,) (order x, y, z, w), ``rmse =
        sqrt(mean(mse))``.
    """
    a = np.asarray(q_est, dtype=float)
    b = np.asarray(q_true, dtype=float)
    if a.ndim != 2 or a.shape[1] != 4 or a.shape != b.shape:
        raise ValueError(f'q_est and q_true must both have shape (N, 4), got {a.shape}, '
                         f'{b.shape}')
    if truth_sign not in ('as_is', 'positive'):
        raise ValueError(f"truth_sign must be 'as_is' or 'positive', got {truth_sign!r}")
    if truth_sign == 'positive':
        b = positive_scalar(b)
    if not 0 <= start < a.shape[0]:
        raise ValueError(f'start must be in [0, {a.shape[0]}), got {start}')
    mse = np.mean((a[start:] - b[start:]) ** 2, axis=0)
    return mse, float(np.sqrt(np.mean(mse)))


def positive_scalar(q):
    """Return ``q`` with every row whose scalar part ``w`` is negative negated (same attitude).

    :param q: quaternions x, y, z, w, shape (N, 4).
    :returns: shape (N, 4), ``w >= 0``.
    """
    q = np.asarray(q, dtype=float)
    return np.where(q[..., 3:] < 0.0, -q, q)


def format_note_line(name, mse, rmse):
    """Return the note's printout line, e.g. ``state MSE of EKFForQuat: [8.50e-06 ...], RMSE: 0.004317``.

    :param name: the estimator's name, e.g. ``EKFForQuat``.
    :param mse: per-component MSE, shape (4,).
    :param rmse: the RMSE.
    """  # noqa: E501 - the example line is quoted whole
    values = ' '.join(f'{float(v):.2e}' for v in np.asarray(mse, dtype=float).reshape(-1))
    return f'state MSE of {name}: [{values}], RMSE: {float(rmse):.6f}'


def load_broad_intervals(sidecar_path):
    """Return a BROAD trial's movement intervals as ``[(start_ns, end_ns), ...]``, half-open.

    ``start_ns`` is the stamp of the first movement sample, ``end_ns`` the (exclusive) stamp
    the sample after the last one would have.

    :param sidecar_path: the ``<trial>.broad.json`` file, or the trial's bag folder (its
        sidecar is then ``<folder>.broad.json`` beside it).
    :raises ValueError: when the file is missing or has no valid intervals.
    """
    p = Path(sidecar_path)
    if p.is_dir():
        p = p.with_name(p.name + '.broad.json')
    try:
        data = json.loads(p.read_text())
        intervals = [(int(iv['start_stamp_ns']), int(iv['end_stamp_ns']))
                     for iv in data['movement_intervals']]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f'{p}: not a BROAD sidecar with movement_intervals ({err})') from None
    if not intervals or any(b <= a for a, b in intervals):
        raise ValueError(f'{p}: empty or invalid movement_intervals')
    return intervals


def _rotation_z(angle):
    half = 0.5 * angle
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


MODES = ('9d', '6d', 'inclination')


def broad_rmse(stamps_est, q_est, stamps_ref, q_ref, intervals_ns, mode='9d'):
    """Score estimates under BROAD's rule (README of the BROAD bags, "Scoring rule").

    Scored samples: the reference samples whose stamp lies in one of the half-open
    ``intervals_ns``, matched to the estimate with exactly the same stamp (if an estimate
    stamp repeats, the last one counts). Error per sample: the angle of
    ``q_est (x) q_ref^-1``; score: RMS in degrees. ``6d`` first removes one constant heading
    offset, the circular mean over the scored samples of the errors' rotation about world z
    (heading drift within the trial still counts); ``inclination`` scores the inclination
    part of each error only.

    :param stamps_est: estimate stamps in ns, shape (M,) int.
    :param q_est: estimates x, y, z, w, shape (M, 4), body orientation in world.
    :param stamps_ref: reference stamps in ns, shape (N,) int.
    :param q_ref: reference x, y, z, w, shape (N, 4).
    :param intervals_ns: ``[(start_ns, end_ns), ...]`` half-open, e.g. from
        ``load_broad_intervals``.
    :param mode: ``9d``, ``6d`` or ``inclination``.
    :returns: ``BroadScore``.
    """
    if mode not in MODES:
        raise ValueError(f'mode must be one of {", ".join(MODES)}, got {mode!r}')
    se = np.asarray(stamps_est, dtype=np.int64).reshape(-1)
    sr = np.asarray(stamps_ref, dtype=np.int64).reshape(-1)
    qe = _quats(q_est, 'q_est') if len(se) else np.zeros((0, 4))
    qr = _quats(q_ref, 'q_ref') if len(sr) else np.zeros((0, 4))
    if qe.shape[0] != se.shape[0] or qr.shape[0] != sr.shape[0]:
        raise ValueError('stamps and quaternions must have the same length')
    ref_idx = np.nonzero(in_intervals(sr, intervals_ns))[0]
    # Match by exact stamp; with repeated estimate stamps the last one wins.
    order = np.argsort(se, kind='stable')
    se_sorted = se[order]
    pos = np.searchsorted(se_sorted, sr[ref_idx], side='right') - 1
    ok = (pos >= 0) & (se_sorted[np.clip(pos, 0, None)] == sr[ref_idx]) if len(se) else \
        np.zeros(ref_idx.shape, dtype=bool)
    n_missing = int(np.count_nonzero(~ok))
    est_idx = order[pos[ok]]
    ref_idx = ref_idx[ok]
    n = len(ref_idx)
    if n == 0:
        return BroadScore(math.nan, 0, n_missing)
    e = qm.multiply(qe[est_idx], qm.inverse(qr[ref_idx]))
    offset = 0.0
    if mode == '6d':
        _, heading, _ = _split(e)
        offset = math.atan2(float(np.mean(np.sin(heading))), float(np.mean(np.cos(heading))))
        e = qm.multiply(_rotation_z(-offset), e)
    total, _, inclination = _split(e)
    angles = inclination if mode == 'inclination' else total
    rmse = math.degrees(math.sqrt(float(np.mean(angles ** 2))))
    return BroadScore(rmse, n, n_missing, math.degrees(offset))


def in_intervals(stamps_ns, intervals_ns):
    """Return which stamps lie in one of the half-open intervals, shape (N,) bool.

    :param stamps_ns: stamps in ns, shape (N,) int.
    :param intervals_ns: ``[(start_ns, end_ns), ...]`` half-open.
    """
    sr = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    in_iv = np.zeros(sr.shape, dtype=bool)
    for start, end in intervals_ns:
        in_iv |= (sr >= int(start)) & (sr < int(end))
    return in_iv


def broad_rmse_batches(batches, modes=('9d',), n_missing=0):
    """Score matched samples under BROAD's rule a batch at a time; return a score per mode.

    The scores of ``broad_rmse`` (see there) for the same scored samples, computed from sums
    over the batches instead of from all samples at once, so the memory is one batch. In
    ``6d`` mode the heading offset (the circular mean over every scored sample) comes before
    the errors, so ``batches`` is then gone over twice; otherwise once. The floats depend on
    where the batches are cut (cut them the same way to get the same floats).

    :param batches: a function returning a new iterable of ``(q_est (j, 4), q_ref (j, 4))``
        batches at each call: the estimates and references (x, y, z, w) of the scored samples
        (reference samples inside the movement intervals that have an estimate of their
        stamp), in any order.
    :param modes: the modes to score, each one of ``MODES``.
    :param n_missing: reference samples inside the intervals without an estimate (copied to
        the scores).
    :returns: ``[BroadScore]``, one per mode.
    """
    modes = tuple(modes)
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f'modes must be in {", ".join(MODES)}, got {bad[0]!r}')
    sq = dict.fromkeys(MODES, 0.0)
    sin_sum = cos_sum = 0.0
    n = 0
    for qe, qr in batches():
        if not len(qe):
            continue
        total, heading, inclination = _split(error_quaternion(qe, qr))
        sq['9d'] += float(np.sum(total ** 2))
        sq['inclination'] += float(np.sum(inclination ** 2))
        sin_sum += float(np.sum(np.sin(heading)))
        cos_sum += float(np.sum(np.cos(heading)))
        n += len(qe)
    if n == 0:
        return [BroadScore(math.nan, 0, n_missing) for _ in modes]
    offset = 0.0
    if '6d' in modes:
        offset = math.atan2(sin_sum / n, cos_sum / n)
        rot = _rotation_z(-offset)
        for qe, qr in batches():
            if len(qe):
                total, _, _ = _split(qm.multiply(rot, error_quaternion(qe, qr)))
                sq['6d'] += float(np.sum(total ** 2))
    return [BroadScore(math.degrees(math.sqrt(sq[m] / n)), n, n_missing,
                       math.degrees(offset) if m == '6d' else 0.0) for m in modes]


def convergence_time(t, err, threshold):
    """Return the time from ``t[0]`` after which ``err`` stays at or below ``threshold``.

    :param t: sample times, shape (N,), increasing (any unit; the result has the same unit).
    :param err: errors, shape (N,), e.g. angles in rad.
    :param threshold: the bound, same unit as ``err``.
    :returns: ``t[i] - t[0]`` of the first sample ``i`` from which every error is within the
        bound (0.0 when all are), or nan when the last sample is above it.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    err = np.asarray(err, dtype=float).reshape(-1)
    if t.shape != err.shape or t.size == 0:
        raise ValueError(f't and err must be non-empty and equally long, got {t.shape}, '
                         f'{err.shape}')
    above = np.nonzero(~(err <= threshold))[0]
    if above.size == 0:
        return 0.0
    i = int(above[-1]) + 1
    if i >= t.size:
        return math.nan
    return float(t[i] - t[0])


# Two-sided 95 % bands of a chi-square variable with 1, 2 and 3 degrees of freedom (the 2.5 %
# and 97.5 % quantiles): a consistent filter's per-sample NEES lies inside 95 % of the time.
CHI2_BAND_95 = {1: (9.821e-4, 5.0239), 2: (5.0636e-2, 7.3778), 3: (0.21580, 9.3484)}
# The parts of the attitude error that ``nees_sums`` scores: (name, world axes, dof).
NEES_PARTS = (('attitude', (0, 1, 2), 3), ('inclination', (0, 1), 2), ('heading', (2,), 1))


def rotation_error_world(q_est, q_true):
    """Return the rotation vectors of ``q_est (x) q_true^-1``, world axes, rad, shape (N, 3).

    The vector ``angle * axis`` of the error rotation (its world-frame axis: the frame of the
    published ``orientation_covariance``), the shorter way round (sign-invariant).

    :param q_est: estimates x, y, z, w, shape (N, 4).
    :param q_true: truth, shape (N, 4).
    """
    return rotation_vector_world(error_quaternion(q_est, q_true))


def rotation_vector_world(e):
    """Return ``rotation_error_world`` from the error quaternions ``e`` (N, 4) of the samples.

    :param e: ``error_quaternion(q_est, q_true)``, shape (N, 4).
    """
    e = np.where(e[:, 3:] < 0.0, -e, e)
    vec = np.linalg.norm(e[:, :3], axis=1)
    angle = 2.0 * np.arctan2(vec, e[:, 3])
    scale = np.where(vec > 1e-12, angle / np.maximum(vec, 1e-300), 2.0)
    return e[:, :3] * scale[:, None]


def _surely_positive_definite(s):
    """Return (N,) bool: the lower triangles of ``s`` (N, d, d), d = 2 or 3, are surely PD.

    True only when every leading minor exceeds ``1e-6 trace^k`` (Sylvester's criterion with
    a margin that rounding cannot cross): then the smallest eigenvalue is above ``4e-6
    trace``, so ``eigvalsh`` (which reads the lower triangle) finds it positive as well.
    False means "not settled here", not "not positive definite".
    """
    d = s.shape[-1]
    a, b, c = s[:, 0, 0], s[:, 1, 0], s[:, 1, 1]
    m2 = a * c - b * b
    if d == 2:
        tr = a + c
        return (a > 0.0) & (m2 > 1e-6 * tr * tr)
    dd, e, f = s[:, 2, 0], s[:, 2, 1], s[:, 2, 2]
    tr = a + c + f
    det = a * (c * f - e * e) - b * (b * f - e * dd) + dd * (b * e - c * dd)
    with np.errstate(invalid='ignore', over='ignore'):
        return (a > 0.0) & (m2 > 1e-6 * (a + c) ** 2) & (det > 1e-6 * tr ** 3)


def _quadratic_form_inverse(s, e):
    """Return ``e^T s^-1 e`` per sample: ``s`` (N, d, d) symmetric positive definite, d <= 3.

    By the Cholesky factor ``s = L L^T`` written out (``|L^-1 e|^2``; the lower triangle of
    ``s`` is read), as accurate as ``np.linalg.solve`` without its cost of about a
    microsecond per matrix; a row whose factor breaks down (a pivot not positive after
    rounding) is solved by ``np.linalg.solve``.

    :param s: (N, d, d) matrices.
    :param e: (N, d) vectors.
    """
    d = s.shape[-1]
    if d == 1:
        return e[:, 0] * (e[:, 0] / s[:, 0, 0])
    if d not in (2, 3):
        raise ValueError(f'only 1, 2 or 3 dimensions, got {d}')
    with np.errstate(invalid='ignore', divide='ignore'):
        l00 = np.sqrt(s[:, 0, 0])
        l10 = s[:, 1, 0] / l00
        l11 = np.sqrt(s[:, 1, 1] - l10 * l10)
        y0 = e[:, 0] / l00
        y1 = (e[:, 1] - l10 * y0) / l11
        out = y0 * y0 + y1 * y1
        if d == 3:
            l20 = s[:, 2, 0] / l00
            l21 = (s[:, 2, 1] - l20 * l10) / l11
            l22 = np.sqrt(s[:, 2, 2] - l20 * l20 - l21 * l21)
            y2 = (e[:, 2] - l20 * y0 - l21 * y1) / l22
            out += y2 * y2
    bad = ~np.isfinite(out)
    if np.any(bad):
        out[bad] = np.einsum('ni,ni->n', e[bad],
                             np.linalg.solve(s[bad], e[bad][:, :, None])[:, :, 0])
    return out


def nees_sums(err, cov):
    """Return the sums of the NEES of world-frame attitude errors, per part (``NEES_PARTS``).

    The NEES of a part is ``e_p^T S_p^-1 e_p`` with ``e_p`` the part's components of the error
    and ``S_p`` the matching block of the covariance: ``attitude`` all three, ``inclination``
    the horizontal two (x, y: the world z axis is vertical in ENU, NWU and NED), ``heading``
    the vertical one. Samples whose block is not positive definite or not finite count as
    ``bad`` (never in the band).

    :param err: world-frame rotation errors, rad, shape (N, 3) (``rotation_error_world``).
    :param cov: published orientation covariances, rad^2, world axes, shape (N, 3, 3).
    :returns: ``{part: {'n', 'nees', 'inside', 'bad', 'err2', 'trace'}}`` sums over the
        samples: NEES, samples inside ``CHI2_BAND_95``, squared error norm and covariance
        trace (both rad^2).
    """
    err = np.asarray(err, dtype=float).reshape(-1, 3)
    cov = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    if err.shape[0] != cov.shape[0]:
        raise ValueError(f'err (N, 3) and cov (N, 3, 3) must be equally long, got '
                         f'{err.shape}, {cov.shape}')
    out = {}
    finite = bool(np.all(np.isfinite(err))) and bool(np.all(np.isfinite(cov)))
    for name, axes, dof in NEES_PARTS:
        ix = slice(axes[0], axes[-1] + 1)  # the parts' axes are consecutive
        e = err[:, ix]
        s = cov[:, ix, ix]
        if finite:
            ok = np.ones(len(e), dtype=bool)
        else:
            ok = np.all(np.isfinite(s.reshape(len(s), dof * dof)), axis=1) & \
                np.all(np.isfinite(e), axis=1)
        if dof > 1:
            # eigvalsh only where the leading minors do not settle it with a wide margin
            # (the same answer: ``_surely_positive_definite``).
            check = ok & ~_surely_positive_definite(s)
            if np.any(check):
                ok[check] = np.linalg.eigvalsh(s[check])[:, 0] > 0.0
        else:
            ok &= s[:, 0, 0] > 0.0
        all_ok = bool(np.all(ok))
        if all_ok:  # the common case: no copies (the same sums)
            s_ok, e_ok = s, e
        else:
            s_ok = np.where(ok[:, None, None], s, np.eye(dof))
            e_ok = np.where(ok[:, None], e, 0.0)
        nees = _quadratic_form_inverse(s_ok, e_ok)
        trace = np.trace(s_ok, axis1=1, axis2=2)
        if not all_ok:
            nees, e_ok, trace = nees[ok], e[ok], trace[ok]
        lo, hi = CHI2_BAND_95[dof]
        out[name] = {'n': len(e), 'nees': float(np.sum(nees)),
                     'inside': int(np.count_nonzero((nees >= lo) & (nees <= hi))),
                     'bad': int(np.count_nonzero(~ok)),
                     'err2': float(np.sum(np.square(e_ok))), 'trace': float(np.sum(trace))}
    return out


def add_nees_sums(total, part):
    """Add the ``nees_sums`` result ``part`` into ``total`` (same layout; empty dict at first)."""
    for name, sums in part.items():
        acc = total.setdefault(name, dict.fromkeys(sums, 0))
        for k, v in sums.items():
            acc[k] += v
    return total


def nees_summary(sums):
    """Return the honesty scores of ``nees_sums`` totals per part.

    ``mean_nees`` (consistent: the part's degrees of freedom), ``inside_band`` the fraction of
    the samples inside the two-sided 95 % band (consistent: 0.95), ``trace_ratio`` the mean
    squared error over the mean published variance (``sum |e|^2 / sum trace S``; 1: honest,
    below: the covariance is too large, above: too small), ``samples``. None where no sample.
    """
    out = {}
    for name, _, dof in NEES_PARTS:
        s = sums.get(name)
        n = 0 if s is None else s['n']
        good = 0 if s is None else s['n'] - s['bad']
        out[name] = {
            'dof': dof, 'samples': n,
            'mean_nees': s['nees'] / good if good else None,
            'inside_band': s['inside'] / n if n else None,
            'trace_ratio': s['err2'] / s['trace'] if good and s['trace'] > 0.0 else None}
    return out
