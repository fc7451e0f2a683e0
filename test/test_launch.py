"""The launch file: it loads, declares its arguments, and they reach the node.

``launch`` and ``launch_ros`` have no wheels here, so the real ones are used when importable
and small stand-ins otherwise: the stand-ins record what the file builds (arguments, the
Node action) and turn the Node into the command line launch_ros would run
(``--ros-args -r __node:= -r __ns:= --params-file ... -p ... -r from:=to``). That command line
then starts the real node (in this process), whose namespace, topics and parameters are
checked. Not covered: launch_ros's own substitution and command-line code.
"""

import importlib.util
import sys
import types

from conftest import CONFIG_DIR, REPO_ROOT
import pytest

LAUNCH_FILE = REPO_ROOT / 'launch' / 'attitude_estimator.launch.py'


class _Recorded:
    """A stand-in action or substitution: keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(_Recorded):
    def perform(self, context):
        return context[self.args[0]]


class PathJoinSubstitution(_Recorded):
    def perform(self, context):
        return '/'.join(_perform(p, context) for p in self.args[0])


class FindPackageShare(_Recorded):
    def perform(self, context):
        return str(context['__share__'])


class ParameterValue(_Recorded):
    def perform(self, context):
        text = _perform(self.args[0], context)
        if self.kwargs.get('value_type') is bool:
            return {'true': True, 'false': False}[text.lower()]
        return text


def _perform(value, context):
    return value.perform(context) if hasattr(value, 'perform') else value


def _stub_modules():
    """Return the stand-in modules of launch and launch_ros."""
    mods = {}
    for name in ('launch', 'launch.actions', 'launch.substitutions', 'launch_ros',
                 'launch_ros.actions', 'launch_ros.parameter_descriptions',
                 'launch_ros.substitutions'):
        mods[name] = types.ModuleType(name)
    mods['launch'].LaunchDescription = type('LaunchDescription', (_Recorded,), {})
    mods['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument', (_Recorded,),
                                                        {})
    mods['launch.substitutions'].LaunchConfiguration = LaunchConfiguration
    mods['launch.substitutions'].PathJoinSubstitution = PathJoinSubstitution
    mods['launch_ros.actions'].Node = type('Node', (_Recorded,), {})
    mods['launch_ros.parameter_descriptions'].ParameterValue = ParameterValue
    mods['launch_ros.substitutions'].FindPackageShare = FindPackageShare
    return mods


@pytest.fixture()
def description(monkeypatch):
    """Load the launch file (with stand-ins when launch_ros is absent); return its description."""
    if importlib.util.find_spec('launch_ros') is None:
        for name, module in _stub_modules().items():
            monkeypatch.setitem(sys.modules, name, module)
        stubbed = True
    else:
        stubbed = False
    spec = importlib.util.spec_from_file_location('attitude_estimator_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description(), stubbed


def _command_line(node, context):
    """Return the ROS arguments launch_ros gives the node, from the stand-in Node action."""
    kw = node.kwargs
    args = ['--ros-args', '-r', f'__node:={kw["name"]}']
    ns = _perform(kw['namespace'], context)
    if ns:
        args += ['-r', f'__ns:=/{ns.strip("/")}']
    for p in kw['parameters']:
        if isinstance(p, dict):
            for k, v in p.items():
                v = _perform(v, context)
                args += ['-p', f'{k}:={str(v).lower() if isinstance(v, bool) else v}']
        else:
            args += ['--params-file', _perform(p, context)]
    for src, dst in kw['remappings']:
        args += ['-r', f'{src}:={_perform(dst, context)}']
    return args


def test_launch_file_declares_the_documented_arguments(description):
    ld, _ = description
    (entities,) = ld.args
    declared = {e.args[0]: e.kwargs for e in entities if type(e).__name__ ==
                'DeclareLaunchArgument'}
    assert set(declared) == {'params_file', 'namespace', 'imu_topic', 'mag_topic',
                             'use_sim_time'}
    assert all(d.get('description') for d in declared.values())
    (node,) = [e for e in entities if type(e).__name__ == 'Node']
    assert node.kwargs['package'] == 'estimator'
    assert node.kwargs['executable'] == 'attitude_estimator'


@pytest.mark.ros
def test_launch_arguments_reach_the_node(description, tmp_path):
    import rclpy

    from estimator.node import node_class

    ld, stubbed = description
    if not stubbed:
        pytest.skip('launch_ros is installed: run `ros2 launch` instead')
    (entities,) = ld.args
    defaults = {e.args[0]: e.kwargs['default_value'] for e in entities
                if type(e).__name__ == 'DeclareLaunchArgument'}
    context = {'__share__': CONFIG_DIR.parent}
    context.update({k: _perform(v, context) for k, v in defaults.items()})
    assert context['params_file'] == f'{CONFIG_DIR.parent}/config/estimator.yaml'
    params = tmp_path / 'p.yaml'
    params.write_text('/**:\n  ros__parameters:\n    accel_noise: 0.25\n')
    context.update(params_file=str(params), namespace='launch_test', imu_topic='/xsens/imu',
                   mag_topic='/xsens/mag', use_sim_time='true')
    (node_action,) = [e for e in entities if type(e).__name__ == 'Node']
    cli = _command_line(node_action, context)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = node_class()(context=ctx, cli_args=cli)
        try:
            assert node.get_fully_qualified_name() == '/launch_test/attitude_estimator'
            assert node.get_parameter('use_sim_time').value is True
            assert node.get_parameter('accel_noise').value == 0.25
            topics = {s.topic_name for s in node.subscriptions}
            assert {'/xsens/imu', '/xsens/mag'} <= topics, topics
            assert any(p.topic_name == '/launch_test/attitude/pose' for p in node.publishers)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
