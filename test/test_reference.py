"""The numpy reference (estimator.filter.reference) on its own: batching, state, arguments.

Mixed sets in one call equal the sets one by one, a state copied after k events continues as
one run, the record's modes, clear errors for bad arguments, and its constants are the core's.
(The reference against the kernel after every event: ``test_reference_kernel``; its algebra
and behaviour step by step: ``test_filter_math``, ``test_filter_features``.)
"""

from conftest import BROAD_DIR
import numpy as np
import pytest
from reference_cases import events, messy, motion
from reference_compare import arrays, BROAD_CASES, BROAD_TRIAL, CASES, MIXED

from estimator.filter import layout, reference as ref
from estimator.settings import FilterSettings, NodeSettings


def skip_without_broad(name):
    """Skip a case of the BROAD data when it is not there."""
    if name in BROAD_CASES and not BROAD_TRIAL.exists():
        pytest.skip(f'BROAD data not present ({BROAD_DIR})')


def available_cases():
    """Return the names of the cases whose data are present."""
    return [n for n in CASES if n not in BROAD_CASES or BROAD_TRIAL.exists()]


# ----------------------------------------------------------------------------- batching


def test_mixed_sets_in_one_call_equal_the_sets_one_by_one():
    ns = NodeSettings(accel_rejection_threshold=0.5, use_message_covariance=True)
    msgs = messy(motion(300, seed=7))
    ev = events(msgs)
    n = len(msgs)
    sw, ru, pa, co, st = arrays(MIXED, ns)
    reasons = np.zeros((n, len(MIXED)), dtype=np.int16)
    rindex = np.where(ev[0] == layout.IMU, np.cumsum(ev[0] == layout.IMU) - 1, -1)
    record = np.zeros((int(np.sum(ev[0] == layout.IMU)), len(MIXED), layout.RECORD.size))
    ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, rindex, record, 0)
    # The sets take different branches in the same step (else this would prove nothing).
    differ = np.any(reasons != reasons[:, :1], axis=1)
    assert differ.sum() > 20
    assert len({tuple(r) for r in reasons[differ]}) > 3
    for k, fs in enumerate(MIXED):
        sw1, ru1, pa1, co1, st1 = arrays([fs], ns)
        r1 = np.zeros((n, 1), dtype=np.int16)
        rec1 = np.zeros((record.shape[0], 1, layout.RECORD.size))
        ref.run_events(sw1, ru1, pa1, co1, st1.f, st1.i, *ev, r1, rindex, rec1, 0)
        assert np.array_equal(r1[:, 0], reasons[:, k])
        assert np.array_equal(st1.f[0], st.f[k], equal_nan=True)
        assert np.array_equal(st1.i[0], st.i[k])
        assert np.array_equal(rec1[:, 0], record[:, k], equal_nan=True)


def test_state_transfer_k_events_then_a_copy_continues_as_one_run():
    ns = NodeSettings(use_message_covariance=True)
    settings = [FilterSettings(rest_detection=True, adaptive_external_accel=True,
                               mag_norm_tolerance=0.05, mag_reference_time_constant=2.0)]
    msgs = messy(motion(300, seed=9))
    ev = events(msgs)
    n = len(msgs)
    sw, ru, pa, co, whole = arrays(settings, ns)
    r_whole = np.zeros((n, 1), dtype=np.int16)
    ref.run_events(sw, ru, pa, co, whole.f, whole.i, *ev, r_whole, None, None, 0)
    for k in (37, n - 5):
        _, _, _, _, first = arrays(settings, ns)
        r = np.zeros((n, 1), dtype=np.int16)
        ref.run_events(sw, ru, pa, co, first.f, first.i, *(a[:k] for a in ev), r[:k], None,
                       None, 0)
        resumed = first.copy()
        first.f[:] = np.nan  # the copy must not share memory with the original
        ref.run_events(sw, ru, pa, co, resumed.f, resumed.i, *(a[k:] for a in ev), r[k:],
                       None, None, 0)
        assert np.array_equal(resumed.f, whole.f, equal_nan=True)
        assert np.array_equal(resumed.i, whole.i)
        assert np.array_equal(r, r_whole)


def test_record_q_mode_and_nan_rows_for_events_without_an_estimate():
    ns = NodeSettings()
    msgs = messy(motion(200, seed=2))
    ev = events(msgs)
    imu = np.flatnonzero(ev[0] == layout.IMU)
    rindex = np.full(len(msgs), -1, dtype=np.int64)
    rindex[imu] = np.arange(len(imu))
    out = {}
    for mode, block in ((0, layout.RECORD), (1, layout.RECORD_Q)):
        sw, ru, pa, co, st = arrays([FilterSettings()], ns)
        reasons = np.zeros((len(msgs), 1), dtype=np.int16)
        rec = np.zeros((len(imu), 1, block.size))
        ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, reasons, rindex, rec, mode)
        out[mode] = rec
    yielded = ~np.isnan(out[1][:, 0, 0])
    assert 0 < yielded.sum() < len(imu)
    assert np.array_equal(out[0][:, 0, 0:4], out[1][:, 0], equal_nan=True)
    assert np.all(np.isnan(out[0][~yielded]))


def test_bad_arguments_are_clear_errors():
    sw, ru, pa, co, st = arrays([FilterSettings()], NodeSettings())
    ev = events(motion(4, mag_every=0))
    with pytest.raises(ValueError, match='state_f'):
        ref.run_events(sw, ru, pa, co, st.f[:, :5], st.i, *ev, None, None, None, 0)
    with pytest.raises(ValueError, match='params'):
        ref.reset(sw, ru, pa[:, :3], co, st.f, st.i)
    with pytest.raises(ValueError, match='values'):
        ref.run_events(sw, ru, pa, co, st.f, st.i, ev[0], ev[1], ev[2][:, :3], ev[3], ev[4],
                       None, None, None, 0)
    with pytest.raises(ValueError, match='record_index'):
        ref.run_events(sw, ru, pa, co, st.f, st.i, *ev, None, None, np.zeros((4, 1, 4)), 1)


def test_constants_equal_the_cores():
    from estimator import core
    assert (ref.PLAUSIBLE_GYRO, ref.PLAUSIBLE_ACCEL, ref.PLAUSIBLE_MAG) == (
        core.PLAUSIBLE_GYRO, core.PLAUSIBLE_ACCEL, core.PLAUSIBLE_MAG)
    assert ref.SMALL_ANGLE > 2.0 * ref.SMALL_HALF_ANGLE > 0.0
    assert ref.EXTERNAL_ACCEL_WINDOW == layout.STATE_F.by_name['innovations'].shape[0]
