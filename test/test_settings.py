"""Tests of ``estimator.settings``: defaults, validation, metadata, parameter splitting.

The checks run over every field, so that a setting added later is covered without a new test.
"""

import dataclasses
import math
import typing

import pytest

from estimator.settings import (FilterSettings, NodeSettings, parameter_fields,
                                settings_from_parameters)

CLASSES = (FilterSettings, NodeSettings)
ALL_FIELDS = [(cls, f) for cls in CLASSES for f in dataclasses.fields(cls)]


def _field_ids(item):
    cls, f = item
    return f'{cls.__name__}.{f.name}'


def _kind(f):
    """Return the parameter type of a field: bool, int, float or str."""
    return type(f.default) if f.default is not dataclasses.MISSING else list


def _fields_of(kind):
    return [(c, f) for c, f in ALL_FIELDS if _kind(f) is kind]


NUMERIC = _fields_of(float) + _fields_of(int)
NON_NEGATIVE = [(c, f) for c, f in NUMERIC if f.metadata['low'] is not None
                and f.metadata['low'] >= 0.0]
CHOICES = [(c, f) for c, f in _fields_of(str) if f.metadata['choices'] is not None]


def test_defaults_validate():
    fs, ns = FilterSettings(), NodeSettings()
    assert fs.world_frame in ('enu', 'ned', 'nwu')
    assert settings_from_parameters({}) == (fs, ns)
    # The defaults pass through validation again unchanged.
    assert FilterSettings(**fs.as_dict()) == fs
    assert NodeSettings(**ns.as_dict()) == ns


@pytest.mark.parametrize('item', ALL_FIELDS, ids=_field_ids)
def test_field_metadata(item):
    cls, f = item
    meta = f.metadata
    assert set(meta) >= {'description', 'unit', 'low', 'high', 'choices', 'read_only'}
    assert isinstance(meta['description'], str) and len(meta['description']) > 10
    assert isinstance(meta['read_only'], bool)
    kind = _kind(f)
    assert kind in (bool, int, float, str, tuple), f'{f.name}: unsupported parameter type {kind}'
    # The annotation says the same type as the default.
    hints = typing.get_type_hints(cls)
    assert hints[f.name] is kind, f'{f.name}: annotated {hints[f.name]}, default {kind}'
    if meta['choices'] is not None:
        assert kind is str and f.default in meta['choices']
    lo, hi = meta['low'], meta['high']
    if kind is tuple:  # an array parameter (double array): every element in the range
        assert all(type(v) is float and lo <= v <= hi for v in f.default), f.name
    elif kind in (int, float):
        assert lo is None or lo <= f.default
        assert hi is None or f.default <= hi
        assert lo is None or hi is None or lo < hi
    else:
        assert lo is None and hi is None


@pytest.mark.parametrize('item', _fields_of(float), ids=_field_ids)
def test_float_defaults_and_bounds_are_floats(item):
    """Check float types: ROS ignores ``floating_point_range`` of an integer parameter."""
    _, f = item
    assert type(f.default) is float, f'{f.name} default {f.default!r} must be written as float'
    for bound in ('low', 'high'):
        value = f.metadata[bound]
        assert value is None or type(value) is float, f'{f.name} {bound} {value!r}'


def test_an_int_given_for_a_float_becomes_a_float():
    fs = FilterSettings(gravity=10)
    assert fs.gravity == 10.0 and type(fs.gravity) is float
    assert type(settings_from_parameters({'input_timeout': 2})[1].input_timeout) is float


def _expect_error(cls, name, value):
    with pytest.raises(ValueError) as info:
        cls(**{name: value})
    assert name in str(info.value), f'message {str(info.value)!r} does not name {name}'
    return str(info.value)


@pytest.mark.parametrize('item', NON_NEGATIVE, ids=_field_ids)
def test_negative_value_raises(item):
    cls, f = item
    msg = _expect_error(cls, f.name, -1.0)
    assert 'must be in' in msg


@pytest.mark.parametrize('item', NUMERIC, ids=_field_ids)
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_value_raises(item, bad):
    cls, f = item
    assert 'finite' in _expect_error(cls, f.name, bad)


@pytest.mark.parametrize('item', NUMERIC, ids=_field_ids)
def test_out_of_range_raises(item):
    cls, f = item
    hi = f.metadata['high']
    if hi is None:
        pytest.skip(f'{f.name} has no upper bound')
    _expect_error(cls, f.name, hi * 2.0 + 1.0)
    cls(**{f.name: hi})  # bounds are inclusive


@pytest.mark.parametrize('item', CHOICES, ids=_field_ids)
def test_unknown_choice_raises(item):
    cls, f = item
    msg = _expect_error(cls, f.name, 'no_such_choice')
    for choice in f.metadata['choices']:
        assert choice in msg
        assert getattr(cls(**{f.name: choice}), f.name) == choice


WRONG_TYPES = {
    float: ['1.0', True, None, [1.0]],
    int: ['1', 1.5, True, None],
    bool: [1, 0, 'true', None],
    str: [1, 1.0, True, None],
    tuple: ['1.0', 1.0, True, None, [1.0], ['a', 'b', 'c']],  # array parameters
}


@pytest.mark.parametrize('item', ALL_FIELDS, ids=_field_ids)
def test_wrong_type_raises(item):
    cls, f = item
    for bad in WRONG_TYPES[_kind(f)]:
        _expect_error(cls, f.name, bad)


def test_settings_are_frozen_and_replaced_validates():
    fs = FilterSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        fs.gravity = 1.0
    fs2 = fs.replaced(gravity=9.81, use_mag=False)
    assert (fs2.gravity, fs2.use_mag) == (9.81, False)
    assert fs.gravity == 9.80665  # the original is unchanged
    with pytest.raises(ValueError, match='gyro_noise'):
        fs.replaced(gyro_noise=-1.0)
    with pytest.raises(ValueError, match="unknown setting 'gravityy'"):
        fs.replaced(gravityy=9.81)


def test_settings_from_parameters_splits_and_validates():
    fs, ns = settings_from_parameters({'use_mag': False, 'world_frame': 'ned',
                                       'diagnostics_period': 0.5})
    assert (fs.use_mag, fs.world_frame, ns.diagnostics_period) == (False, 'ned', 0.5)
    assert fs.gravity == FilterSettings().gravity
    with pytest.raises(ValueError, match='accel_noise'):
        settings_from_parameters({'accel_noise': math.nan})
    with pytest.raises(ValueError, match='qos_reliability'):
        settings_from_parameters({'qos_reliability': 'sometimes'})


@pytest.mark.parametrize('params', [
    {'no_such_parameter': 1.0},
    {'gravity': 9.81, 'Gravity': 9.81},
    {'use_sim_time': True},  # a ROS parameter, but not one of ours
])
def test_settings_from_parameters_rejects_unknown_names(params):
    with pytest.raises(ValueError, match='unknown parameter') as info:
        settings_from_parameters(params)
    for name in params:
        if name not in {f.name for f in parameter_fields()}:
            assert name in str(info.value)


def test_parameter_names_are_unique_and_complete():
    names = [f.name for f in parameter_fields()]
    assert len(names) == len(set(names)), 'a name is both a filter and a node setting'
    assert set(names) == set(FilterSettings().as_dict()) | set(NodeSettings().as_dict())
    assert names[0] == dataclasses.fields(FilterSettings)[0].name
