"""The cheaper diagnostics of a replay give the bytes and strings of the formulas they replace.

A report's CDR (``cdr.encode_diagnostic_array``, whose strings are cached as padded records)
must equal rosbags' serialisation for every string length and content, cached or not; the
report's attitude sigmas, formatted from Python floats, must be the strings of numpy's
``degrees(2 sqrt(diag P))`` for every value, NaN and negative ones included.
"""

import math

from conftest import BAGS_DIR
import numpy as np

from estimator import bag, cdr, core, replay


def _rosbags_bytes(stamp, frame, statuses):
    t = bag.TYPESTORE.types
    msg = t[replay.DIAG_ARRAY](header=bag.header(stamp, frame), status=[
        t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=lv, name=n, message=m, hardware_id=h,
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in kv])
        for lv, n, m, h, kv in statuses])
    return bag.serialize(msg, replay.DIAG_ARRAY)


def test_diagnostic_bytes_equal_rosbags_for_any_strings():
    rng = np.random.default_rng(12)
    alphabet = 'abcXYZ019 _.:;-\u00e9\u03c0\u4e2d'

    def text():
        return ''.join(rng.choice(list(alphabet), size=int(rng.integers(0, 12))))

    pool = [text() for _ in range(40)]  # repeated strings: hits of the cache as well
    cdr._STRINGS.clear()
    for _ in range(300):
        pick = (lambda: pool[int(rng.integers(len(pool)))]) if rng.random() < 0.5 else text
        statuses = [(int(rng.integers(0, 3)), pick(), pick(), pick(),
                     [(pick(), pick()) for _ in range(int(rng.integers(0, 6)))])
                    for _ in range(int(rng.integers(0, 4)))]
        stamp = int(rng.integers(-2**40, 2**40))
        frame = pick()
        want = _rosbags_bytes(stamp, frame, statuses)
        assert cdr.encode_diagnostic_array(stamp, frame, statuses) == want
        assert cdr.encode_diagnostic_array(stamp, frame, statuses) == want  # cached now
    assert 0 < len(cdr._STRINGS) <= cdr._STRINGS_MAX


def test_string_cache_stays_bounded():
    cdr._STRINGS.clear()
    for i in range(3 * cdr._STRINGS_MAX):
        parts = []
        cdr._cdr_strings(parts, 1, (str(i), 'k'))
    assert len(cdr._STRINGS) <= cdr._STRINGS_MAX


def test_sigma_strings_equal_numpy_formulas():
    rng = np.random.default_rng(3)
    values = np.concatenate((rng.uniform(0, 1, 500) * 10.0 ** rng.integers(-30, 5, 500),
                             [0.0, -0.0, -1e-300, -4.0, math.inf, -math.inf, math.nan]))
    for x in values.tolist():
        with np.errstate(invalid='ignore'):
            want = core._fmt(np.degrees(2.0 * np.sqrt(np.float64(x))))
        assert core._fmt(math.degrees(2.0 * core._sqrt(x))) == want, x


def test_report_values_equal_the_numpy_formatting(monkeypatch):
    cores = []
    init = core.EstimatorCore.__init__

    def keep(self, *args, **kwargs):
        init(self, *args, **kwargs)
        cores.append(self)
    monkeypatch.setattr(core.EstimatorCore, '__init__', keep)
    replay.replay_bag(BAGS_DIR / 'seed_reference')
    c = cores[0]
    f = c.filter
    assert f.initialized
    values = dict(c.diagnostic_status(c._last_imu_rx_ns + 10**7).values)
    sigma = np.degrees(np.asarray(f.attitude_sigma, dtype=float))
    for a, s in zip('xyz', sigma):
        assert values[f'attitude_sigma_{a}_deg'] == f'{s:.6g}'
    for a, b, g in zip('xyz', f.accel_bias, f.gyro_bias):
        assert values[f'accel_bias_{a}_m_s2'] == f'{b:.6g}'
        assert values[f'gyro_bias_{a}_rad_s'] == f'{g:.6g}'
    assert values['orientation_xyzw'] == ' '.join(f'{x:.6g}' for x in f.q)
    assert values['covariance_trace'] == f'{float(f.trace_P):.6g}'
