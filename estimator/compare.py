"""Compare the seed note's two switches (sign flip x A-matrix block) on one bag.

Replays the bag four times through the same ``EstimatorCore`` as ``estimator replay``, with
every combination of ``sign_flip`` (false, true) and ``a_matrix_block`` (skew, zero), the
other settings from ``--params-file`` / ``-p``, and prints a table like the note's: the raw
per-component MSE of the quaternion and its RMSE (no sign alignment, as in the note), the
sign-invariant attitude error RMSE in degrees and the time per filter step. The bag needs
``/ground_truth/pose``.

Exit codes: 0 success, 2 bad arguments or unreadable input (one line on stderr).
"""

import json

from estimator import replay
from estimator.params import load_settings

COMBINATIONS = ((False, 'skew'), (False, 'zero'), (True, 'skew'), (True, 'zero'))


def _label(sign_flip, block):
    return f'{"flip" if sign_flip else "no flip"}, {"-[y_g x]" if block == "skew" else "0"}'


def compare_bag(input_bag, filter_settings=None, node_settings=None, *,
                imu_topic=replay.IMU_TOPIC, mag_topic=replay.MAG_TOPIC,
                gt_topic=replay.GT_TOPIC):
    """Replay a bag with the four switch combinations; return a list of row dicts.

    :param input_bag: a bag with IMU and ground-truth topics.
    :param filter_settings: the base ``FilterSettings`` (its switches are overridden).
    :raises ValueError: when the bag cannot be read or has no ground truth.
    """
    inputs = replay.load_inputs(input_bag, imu_topic, mag_topic, gt_topic)
    if inputs.gt_q is None:
        raise ValueError(f'{input_bag}: no ground truth ({gt_topic}) to compare against')
    if filter_settings is None:
        filter_settings, node_settings = load_settings()
    rows = []
    for sign_flip, block in COMBINATIONS:
        fs = filter_settings.replaced(sign_flip=sign_flip, a_matrix_block=block)
        r = replay.run_inputs(inputs, fs, node_settings)
        m = r.metrics
        rows.append({'setting': _label(sign_flip, block), 'sign_flip': sign_flip,
                     'a_matrix_block': block, 'note_mse': m.get('note_mse'),
                     'note_rmse': m.get('note_rmse'), 'angle_rmse_deg': m.get('angle_rmse_deg'),
                     'cpu_per_step_ms': r.cpu_per_step_s * 1e3})
    return rows


def format_table(rows):
    """Return the comparison as the lines of a Markdown table."""
    lines = ['| setting | per-component MSE of q (x y z w) | RMSE (raw) | angle RMSE [deg] | '
             'cpu per step |', '| --- | --- | --- | --- | --- |']
    for r in rows:
        mse = ' '.join(f'{v:.2e}' for v in r['note_mse'])
        lines.append(f'| {r["setting"]} | {mse} | {r["note_rmse"]:.6f} | '
                     f'{r["angle_rmse_deg"]:.4f} | {r["cpu_per_step_ms"]:.3f} ms |')
    return lines


def add_arguments(parser):
    """Add the ``estimator compare`` arguments to ``parser``."""
    parser.add_argument('input_bag', metavar='INPUT_BAG',
                        help='rosbag2 bag with IMU and ground truth (MCAP or sqlite3)')
    replay.add_settings_arguments(parser)
    replay.add_topic_arguments(parser)
    parser.add_argument('--json', action='store_true',
                        help='print the rows as one JSON object on the last line')


def run(args):
    """Run ``estimator compare``; return the exit code."""
    try:
        fs, ns, frame_note = replay.settings_for_bag(args.input_bag, args.params_file,
                                                     args.params, *replay.parameter_scope(args))
        print(frame_note, flush=True)
        rows = compare_bag(args.input_bag, fs, ns, imu_topic=args.imu_topic,
                           mag_topic=args.mag_topic, gt_topic=args.gt_topic)
    except ValueError as err:
        return replay.error('estimator compare', err)
    for line in format_table(rows):
        print(line)
    if args.json:
        print(json.dumps({'input': str(args.input_bag), 'rows': rows,
                          'settings': replay.settings_dict(fs, ns)}))
    return 0
