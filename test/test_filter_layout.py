"""Tests of estimator.filter.layout: the generated C header, encodings and named views."""

from conftest import REPO_ROOT
import numpy as np
import pytest

from estimator.filter import layout
from estimator.settings import FilterSettings, NodeSettings


def test_committed_header_is_current():
    path = REPO_ROOT / 'estimator' / 'filter' / 'layout.h'
    assert path.read_text() == layout.header(), (
        'estimator/filter/layout.h is stale: run python -m estimator.filter.layout --header '
        '> estimator/filter/layout.h')


def test_every_setting_is_a_switch_or_a_param():
    names = set(layout.SWITCHES.names()) | set(layout.PARAMS.names())
    for f in FilterSettings.__dataclass_fields__:
        assert f in names
    for name in layout.RULES.names():
        assert hasattr(NodeSettings(), name)


def test_switches_must_agree_across_sets():
    with pytest.raises(ValueError, match='world_frame'):
        layout.encode_switches([FilterSettings(), FilterSettings(world_frame='ned')])
    sw = layout.encode_switches([FilterSettings(world_frame='ned', use_mag=False)])
    assert layout.switch(sw, 'world_frame') == 'ned'
    assert layout.switch(sw, 'use_mag') is False


def test_state_views_are_views_by_name():
    s = layout.State(3)
    s.q = [0.0, 0.0, 0.0, 1.0]
    assert s.q.shape == (3, 4) and np.all(s.q[:, 3] == 1.0)
    s.P[1] = np.eye(9)
    assert s.f[1, layout.STATE_F.slice('P')].reshape(9, 9)[4, 4] == 1.0
    s.time = [1.0, 2.0, 3.0]
    assert s.time.tolist() == [1.0, 2.0, 3.0]
    s.counters[2, layout.REASON['imu_gap']] += 1
    assert s.counter_dict(2) == {'imu_gap': 1}
    with pytest.raises(AttributeError):
        s.nonexistent_field  # noqa: B018 (the access is the test)


def test_coefficients_follow_the_settings():
    fs = [FilterSettings(), FilterSettings(gravity=9.0, magnetic_declination=0.5)]
    coeffs = layout.coefficients(layout.encode_params(fs), layout.encode_switches(fs))
    c = layout.View(layout.COEFFS, coeffs)
    assert c.g_z.tolist() == [9.80665, 9.0]
    assert np.allclose(c.mag_north[1], [np.sin(0.5), np.cos(0.5), 0.0])
    assert np.allclose(np.cross(c.up, c.mag_north), c.mag_west)


def test_a_stale_kernel_build_is_an_import_error(monkeypatch):
    import importlib
    import sys

    from estimator.filter import _kernel
    assert _kernel.LAYOUT_HASH == layout.layout_hash()
    monkeypatch.setattr(layout, 'layout_hash', lambda: 'not-the-build')
    monkeypatch.delitem(sys.modules, 'estimator.filter.kernel', raising=False)
    with pytest.raises(ImportError, match='stale'):
        importlib.import_module('estimator.filter.kernel')
    monkeypatch.undo()
    importlib.import_module('estimator.filter.kernel')


def test_a_missing_kernel_build_is_an_import_error(monkeypatch):
    import importlib
    import sys

    import estimator.filter
    monkeypatch.setitem(sys.modules, 'estimator.filter._kernel', None)  # import fails
    monkeypatch.delattr(estimator.filter, '_kernel', raising=False)
    monkeypatch.delitem(sys.modules, 'estimator.filter.kernel', raising=False)
    with pytest.raises(ImportError, match='missing'):
        importlib.import_module('estimator.filter.kernel')
