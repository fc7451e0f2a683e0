"""The quiet magnetometer in the core's diagnostics: ``mag_timeout`` and the heading sigma."""

import numpy as np
import pytest

from estimator import bag
from estimator.core import EstimatorCore, OK, WARN
from estimator.settings import FilterSettings, NodeSettings

G = 9.80665
DT_NS = 10_000_000  # 100 Hz
T0 = 1_000_000_000
MAG = (2.0e-5, 0.0, -4.0e-5)  # ENU-ish field: north and down


def _run(core, n0, n1, mag=True):
    """Feed still IMU samples n0..n1-1 (and a magnetometer sample with every fourth)."""
    for i in range(n0, n1):
        t = T0 + i * DT_NS
        if mag and i % 4 == 0:
            core.on_mag(bag.mag_msg(t, 'imu', MAG))
        core.on_imu(bag.imu_msg(t, 'imu', [0.0, 0.0, 0.0], [0.0, 0.0, G]))
    return T0 + (n1 - 1) * DT_NS


def _values(report):
    return dict(report.values)


def test_mag_timeout_warns_and_heading_sigma_grows_without_the_magnetometer():
    core = EstimatorCore(FilterSettings(), NodeSettings(mag_timeout=0.5))
    last = _run(core, 0, 500)
    r = core.diagnostic_status(last)
    assert r.level == OK, r.message
    sigma_with = float(_values(r)['heading_sigma_deg'])
    assert float(_values(r)['time_since_last_mag_s']) == pytest.approx(0.03)  # sample 496
    last = _run(core, 500, 540, mag=False)  # 0.4 s: not yet
    assert core.diagnostic_status(last).level == OK
    sigmas = []
    for n in range(540, 1440, 100):
        last = _run(core, n, n + 100, mag=False)
        r = core.diagnostic_status(last)
        assert r.level == WARN and 'no magnetometer message for' in r.message, r.message
        sigmas.append(float(_values(r)['heading_sigma_deg']))
    assert np.all(np.diff(sigmas) > 0) and sigmas[0] > sigma_with, (sigma_with, sigmas)
    # The heading sigma is the world-vertical part of the orientation covariance.
    cov = core.filter.orientation_covariance_world()
    assert sigmas[-1] == pytest.approx(np.degrees(np.sqrt(cov[2][2])), rel=1e-5)
    last = _run(core, 1440, 1540)  # the magnetometer back
    r = core.diagnostic_status(last)
    assert r.level == OK and float(_values(r)['heading_sigma_deg']) < sigmas[-1]


def test_mag_timeout_off_and_without_use_mag():
    for fs, ns in ((FilterSettings(), NodeSettings(mag_timeout=0.0)),
                   (FilterSettings(use_mag=False), NodeSettings(mag_timeout=0.5))):
        core = EstimatorCore(fs, ns)
        last = _run(core, 0, 300, mag=False)
        assert core.diagnostic_status(last).level == OK


def test_magnetometer_never_received():
    core = EstimatorCore(FilterSettings(), NodeSettings(mag_timeout=0.5))
    assert 'no magnetometer' not in core.diagnostic_status(T0).message
    last = _run(core, 0, 100, mag=False)
    r = core.diagnostic_status(last)
    assert r.level == WARN and 'no magnetometer message received in 0.99 s' in r.message
