"""Plots of a replay (matplotlib, Agg backend: no display needed)."""

from pathlib import Path

import numpy as np

from estimator import metrics
from estimator import quaternion as quat


def _euler_deg(q):
    """Return roll, pitch, yaw in degrees of quaternions (N, 4), shape (N, 3)."""
    return np.degrees(quat.to_euler(quat.normalize(q)))


def _break_wraps(t, angle_deg):
    """Return ``t, angle`` with NaN inserted where the angle wraps, so no line crosses."""
    jumps = np.nonzero(np.abs(np.diff(angle_deg)) > 180.0)[0] + 1
    return np.insert(t, jumps, np.nan), np.insert(angle_deg, jumps, np.nan)


def require_matplotlib():
    """Import matplotlib (Agg backend); raise ImportError when it is not installed."""
    import matplotlib
    matplotlib.use('Agg')


def _plot_nees(ax, result, t, idx, q_true):
    """Plot the per-sample NEES of the attitude error with its 95 % band (truth needed)."""
    ax.set_ylabel('NEES')
    ax.grid(alpha=0.3, which='both')
    if idx is None:
        ax.set_title('no ground truth: no NEES', fontsize=9, loc='left')
        return
    err = metrics.rotation_error_world(result.q[idx], q_true)
    cov = result.orientation_covariance[idx].reshape(-1, 3, 3)
    ok = np.all(np.isfinite(cov.reshape(len(cov), 9)), axis=1) & \
        (np.linalg.eigvalsh(np.where(np.isfinite(cov), cov, 1.0))[:, 0] > 0.0)
    s = np.where(ok[:, None, None], cov, np.eye(3))
    nees = np.einsum('ni,ni->n', err, np.linalg.solve(s, err[:, :, None])[:, :, 0])
    ax.semilogy(t[idx][ok], np.maximum(nees[ok], 1e-6), color='C5', lw=0.6,
                label='NEES (attitude, dof 3)')
    lo, hi = metrics.CHI2_BAND_95[3]
    ax.axhline(lo, color='k', lw=0.8, ls=':')
    ax.axhline(hi, color='k', lw=0.8, ls=':', label='95 % band')
    warm = result.metrics.get('nees_warmup_s')
    if warm is not None:
        ax.axvline(warm, color='0.4', lw=0.8, ls='--', label='end of warm-up')
    part = (result.metrics.get('nees') or {}).get('attitude') or {}
    if part.get('mean_nees') is not None:
        ax.set_title(f'NEES after the warm-up: mean {part["mean_nees"]:.2f}, '
                     f'{100.0 * part["inside_band"]:.1f} % in the 95 % band, trace ratio '
                     f'{part["trace_ratio"]:.2f}', fontsize=9, loc='left')
    ax.legend(loc='upper right', fontsize=8, ncol=3)


def plot_replay(result, path, title=''):
    """Save a figure of a ``ReplayResult`` to ``path`` (PNG).

    Panels: roll, pitch and yaw of the estimate (and of the truth when there is one); the
    attitude error with the 3-sigma bound from ``P``; the covariance trace; the gyro and
    accelerometer bias estimates; the NEES of the attitude error against the published
    covariance with its 95 % band (with truth).

    :param result: ``estimator.replay.ReplayResult``.
    :param path: the PNG file to write.
    :param title: the figure title (e.g. the bag's name).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    if len(result.stamps_ns) == 0:
        raise ValueError('nothing to plot: the replay produced no estimates')
    t0 = result.stamps_ns[0]
    t = (result.stamps_ns - t0) * 1e-9
    est = _euler_deg(result.q)
    has_truth = result.gt_q is not None and result.metrics.get('matched', 0) > 0
    fig, axes = plt.subplots(7, 1, figsize=(11, 17), sharex=True,
                             gridspec_kw={'height_ratios': [1, 1, 1, 1.3, 0.8, 1, 0.9]})
    names = ('roll', 'pitch', 'yaw')
    if has_truth:
        from estimator.replay import matched_truth
        idx, q_true, _ = matched_truth(result)
        tt = t[idx]
        truth = _euler_deg(q_true)
    for i, name in enumerate(names):
        ax = axes[i]
        if has_truth:
            ax.plot(*_break_wraps(tt, truth[:, i]), color='0.55', lw=2.2, label='truth')
        ax.plot(*_break_wraps(t, est[:, i]), color=f'C{i}', lw=0.9, label='estimate')
        ax.set_ylabel(f'{name} [deg]')
        lim = 95.0 if name == 'pitch' else 185.0
        vals = np.concatenate([est[:, i], truth[:, i]]) if has_truth else est[:, i]
        lo, hi = float(np.min(vals)), float(np.max(vals))
        pad = max(0.1 * (hi - lo), 1.0)
        ax.set_ylim(max(lo - pad, -lim), min(hi + pad, lim))
        ax.grid(alpha=0.3)
        ax.legend(loc='upper right', fontsize=8, ncol=2)

    ax = axes[3]
    sigma3 = 3.0 * np.degrees(np.sqrt(np.sum(result.sigma ** 2, axis=1)))
    if has_truth:
        err = metrics.angle_errors(result.q[idx], q_true)
        ax.plot(tt, np.degrees(err.total), color='C3', lw=0.8, label='total error')
        ax.plot(tt, np.degrees(err.inclination), color='C0', lw=0.8, alpha=0.8,
                label='inclination part')
        ax.plot(t, sigma3, color='k', lw=1.0, ls='--', label='3 sigma (|sigma| of P)')
        top = max(np.percentile(np.degrees(err.total), 99.5) * 1.3, 1.0)
        rmse = result.metrics.get('angle_rmse_deg')
        ax.set_title(f'attitude error, RMSE {rmse:.2f} deg', fontsize=9, loc='left')
    else:
        ax.plot(t, sigma3, color='k', lw=1.0, ls='--', label='3 sigma (|sigma| of P)')
        top = max(np.percentile(sigma3, 99.5) * 1.3, 1.0)
        ax.set_title('no ground truth: 3-sigma bound only', fontsize=9, loc='left')
    ax.set_ylim(0, top)
    ax.set_ylabel('angle [deg]')
    ax.grid(alpha=0.3)
    ax.legend(loc='upper right', fontsize=8, ncol=3)

    ax = axes[4]
    ax.semilogy(t, np.maximum(result.trace, 1e-300), color='C4', lw=0.9)
    ax.set_ylabel('trace P')
    ax.grid(alpha=0.3, which='both')

    ax = axes[5]
    for i, a in enumerate('xyz'):
        ax.plot(t, np.degrees(result.gyro_bias[:, i]), color=f'C{i}', lw=1.0,
                label=f'gyro b_{a}')
    ax.set_ylabel('gyro bias [deg/s]')
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    for i, a in enumerate('xyz'):
        ax2.plot(t, result.accel_bias[:, i], color=f'C{i}', lw=0.8, ls=':',
                 label=f'accel b_{a}')
    ax2.set_ylabel('accel bias [m/s^2] (dotted)')
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc='upper right', fontsize=8,
              ncol=6)
    _plot_nees(axes[6], result, t, idx if has_truth else None,
               q_true if has_truth else None)
    axes[6].set_xlabel('time from the first IMU message [s]')

    fs = result.filter_settings
    sub = f'use_mag={fs.use_mag}, sign_flip={fs.sign_flip}, A block={fs.a_matrix_block}, ' \
          f'cpu/step {result.cpu_per_step_s * 1e3:.3f} ms'
    b = result.broad
    if b:
        sub += f', BROAD {b["mode"]} {b["rmse_deg"]:.2f} deg'
    fig.suptitle(f'{title}\n{sub}' if title else sub, fontsize=10)
    fig.tight_layout()
    from estimator.interrupt import output_file

    try:
        with output_file(path) as tmp:  # complete or absent, also on SIGINT/SIGTERM
            fig.savefig(tmp, dpi=80, format=Path(path).suffix[1:].lower() or 'png')
    finally:
        plt.close(fig)
