"""The replay's scores computed over whole arrays in memory: the reference of the tests.

This is how ``estimator.replay.score`` and ``broad_score`` computed them before they went over
chunks: one call of each ``estimator.metrics`` function on every matched sample at once.
"""

import math

import numpy as np

from estimator import metrics

THRESHOLD_DEG = 2.0


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def reference_score(stamps, q, gt_stamps, gt_q, cov=None, warmup_s=30.0):
    """Return ``replay.score``'s dict from the whole arrays of a replay.

    :param cov: (N, 9) the estimates' orientation covariances (None: zeros).
    :param warmup_s: the NEES warm-up (``replay.NEES_WARMUP_S``).
    """
    cov = np.zeros((len(stamps), 9)) if cov is None else np.asarray(cov)
    idx = np.searchsorted(stamps, gt_stamps)
    idx_c = np.minimum(idx, max(len(stamps) - 1, 0))
    ok = (idx < len(stamps)) & (stamps[idx_c] == gt_stamps) if len(stamps) else \
        np.zeros(len(gt_stamps), dtype=bool)
    idx, q_true = idx_c[ok], gt_q[ok]
    out = {'gt_samples': len(gt_stamps), 'matched': len(idx),
           'missing': int(np.count_nonzero(~ok))}
    if len(idx) < 2:
        return out
    q_est = q[idx]
    t_s = (stamps[idx] - stamps[0]) * 1e-9
    err = metrics.angle_errors(q_est, q_true)
    ang = np.degrees(err.total)
    mse, rmse = metrics.raw_component_mse(q_est, q_true)
    conv = metrics.convergence_time(t_s, ang, THRESHOLD_DEG)
    out.update({
        'angle_rmse_deg': _rms(ang),
        'inclination_rmse_deg': _rms(np.degrees(err.inclination)),
        'heading_rmse_deg': _rms(np.degrees(err.heading)),
        'max_error_deg': float(np.max(ang)),
        'note_mse': [float(x) for x in mse],
        'note_rmse': float(rmse),
        'convergence_threshold_deg': THRESHOLD_DEG,
        'convergence_time_s': conv if math.isfinite(conv) else None,
        'nees_warmup_s': warmup_s,
    })
    warm = t_s >= warmup_s
    out['nees'] = metrics.nees_summary(metrics.nees_sums(
        metrics.rotation_error_world(q_est[warm], q_true[warm]),
        cov[idx][warm].reshape(-1, 3, 3)))
    return out


def reference_broad(stamps, q, gt_stamps, gt_q, intervals, use_mag, sidecar):
    """Return ``replay.broad_score``'s dict from the whole arrays of a replay."""
    mode = '9d' if use_mag else '6d'
    args = (stamps, q, gt_stamps, gt_q, intervals)
    total = metrics.broad_rmse(*args, mode=mode)
    incl = metrics.broad_rmse(*args, mode='inclination')
    return {'mode': mode.upper(), 'rmse_deg': total.rmse_deg,
            'inclination_rmse_deg': incl.rmse_deg, 'scored': total.n_scored,
            'missing': total.n_missing, 'heading_offset_deg': total.heading_offset_deg,
            'sidecar': str(sidecar)}


def reference_scores(result, sidecar=None):
    """Return ``(metrics, broad)`` of a ``ReplayResult`` recomputed from its whole arrays."""
    args = (result.stamps_ns, result.q, result.gt_stamps_ns, result.gt_q)
    cov = result.orientation_covariance
    broad = None
    if sidecar is not None:
        broad = reference_broad(*args, metrics.load_broad_intervals(sidecar),
                                result.filter_settings.use_mag, sidecar)
    return reference_score(*args, cov), broad


def assert_scores_close(got, want, rel=1e-9, path='scores'):
    """Assert two score dicts (or lists, numbers) are equal, floats to ``rel``."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), path
        for key in want:
            assert_scores_close(got[key], want[key], rel, f'{path}.{key}')
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), path
        for i, (a, b) in enumerate(zip(got, want)):
            assert_scores_close(a, b, rel, f'{path}[{i}]')
    elif isinstance(want, float) and not isinstance(got, bool):
        assert isinstance(got, float), f'{path}: {got!r} is not a float'
        if math.isnan(want):
            assert math.isnan(got), f'{path}: {got} != nan'
        else:
            assert got == want or abs(got - want) <= rel * abs(want), \
                f'{path}: {got!r} != {want!r} (rel {rel})'
    else:
        assert type(got) is type(want) and got == want, f'{path}: {got!r} != {want!r}'
