"""Tests of estimator.params: parameter files, -p overrides, and the default config file."""

from dataclasses import MISSING

from conftest import CONFIG_DIR
import pytest
import yaml

from estimator import params
from estimator.settings import FilterSettings, NodeSettings, parameter_fields


@pytest.mark.parametrize('text, expected', [
    ('true', True), ('false', False), ('True', True),
    ('1', 1), ('-3', -3), ('1.0', 1.0), ('1e-3', 1e-3), ('2.5E+2', 250.0), ('.5', 0.5),
    ('enu', 'enu'), ('best_effort', 'best_effort'), ("'1'", '1'), ('[1, 2]', [1, 2]),
])
def test_parse_value_types_like_ros(text, expected):
    value = params.parse_value(text)
    assert value == expected
    assert type(value) is type(expected)


def test_parse_override_splits_and_rejects_malformed():
    assert params.parse_override('gyro_noise:=1') == ('gyro_noise', 1)
    assert params.parse_override('world_frame:=ned') == ('world_frame', 'ned')
    with pytest.raises(ValueError, match='NAME:=VALUE'):
        params.parse_override('gyro_noise=1')
    with pytest.raises(ValueError, match='empty name'):
        params.parse_override(':=1')


def _write(tmp_path, text, name='p.yaml'):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_params_file_wildcard_then_node_then_overrides(tmp_path):
    path = _write(tmp_path, """
/**:
  ros__parameters:
    gyro_noise: 1e-4
    use_mag: false
    accel_noise: 1
attitude_estimator:
  ros__parameters:
    gyro_noise: 2.0e-4
/other_node:
  ros__parameters:
    unknown_for_us: 3
""")
    merged = params.merge_parameters(path, ['use_mag:=true'])
    assert merged == {'gyro_noise': 2e-4, 'use_mag': True, 'accel_noise': 1}
    fs, ns = params.load_settings([path], ['use_mag:=true', 'diagnostics_period:=2'])
    assert fs.gyro_noise == 2e-4 and fs.use_mag is True
    assert fs.accel_noise == 1.0 and isinstance(fs.accel_noise, float)  # int accepted
    assert ns.diagnostics_period == 2.0
    assert fs.world_frame == FilterSettings().world_frame


def test_params_file_slash_node_name(tmp_path):
    path = _write(tmp_path, '/attitude_estimator:\n  ros__parameters:\n    sign_flip: true\n')
    fs, _ = params.load_settings(path)
    assert fs.sign_flip is True


def test_unknown_parameter_is_named_with_a_suggestion(tmp_path):
    with pytest.raises(ValueError, match=r"unknown parameter 'gyro_nosie'.*'gyro_noise'"):
        params.load_settings(overrides=['gyro_nosie:=1.0'])
    path = _write(tmp_path, '/**:\n  ros__parameters:\n    group:\n      gyro_noise: 1.0\n')
    with pytest.raises(ValueError, match="unknown parameter 'group.gyro_noise'"):
        params.load_settings(path)


@pytest.mark.parametrize('override, pattern', [
    ('world_frame:=xyz', r'world_frame must be one of enu, ned, nwu'),
    ('gyro_noise:=-1.0', r'gyro_noise must be in \[0.0, 10.0\]'),
    ('use_mag:=1', r'use_mag must be a bool'),
    ('gyro_noise:=abc', r'gyro_noise must be a number'),
    ('accel_noise:=.nan', r'accel_noise must be finite'),
])
def test_bad_values_name_the_parameter_and_what_is_allowed(override, pattern):
    with pytest.raises(ValueError, match=pattern):
        params.load_settings(overrides=[override])


@pytest.mark.parametrize('text, pattern', [
    ('/**: [1, 2\n', 'not valid YAML'),
    ('- 1\n- 2\n', 'must be a mapping'),
    ('/**:\n  gyro_noise: 1.0\n', 'ros__parameters'),
    ('/**:\n  ros__parameters: [1]\n', 'mapping of parameter names'),
])
def test_malformed_files_are_reported(tmp_path, text, pattern):
    with pytest.raises(ValueError, match=pattern):
        params.load_params_file(_write(tmp_path, text))


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(ValueError, match='cannot read parameter file'):
        params.load_params_file(tmp_path / 'nope.yaml')


def test_default_config_lists_every_parameter_at_its_default():
    path = CONFIG_DIR / 'estimator.yaml'
    assert path.read_text() == params.render_default_params_yaml(), \
        'config/estimator.yaml is stale: run python -m estimator.params > config/estimator.yaml'
    values = yaml.safe_load(path.read_text())['/**']['ros__parameters']
    loaded = params.load_params_file(path)
    names = [f.name for f in parameter_fields()]
    assert list(loaded) == names
    for f in parameter_fields():
        default = f.default_factory() if f.default is MISSING else f.default
        if isinstance(default, tuple):  # an array parameter: a YAML list of the same floats
            default = list(default)
        assert loaded[f.name] == default and type(loaded[f.name]) is type(default), f.name
    assert set(values) == set(names)
    fs, ns = params.load_settings(path)
    assert fs == FilterSettings() and ns == NodeSettings()
