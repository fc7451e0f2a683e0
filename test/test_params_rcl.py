"""The offline parameter-file reader (estimator.params) reads files as rcl/rclpy does.

Each case loads the same file into a real rclpy node (``--ros-args --params-file``, the
node's own parameter overrides) and through ``estimator.params``, and the two must agree;
a dump of the running node taken through its parameter services and written the way
``ros2 param dump`` writes it must load in ``estimator replay``.
"""

import json
import threading
import time

import pytest
import yaml

from estimator import cli, params

pytestmark = pytest.mark.ros

KEYS = ['/**', '/**/attitude_estimator', '/auv/attitude_estimator', 'attitude_estimator',
        '/auv/*', '/*', '/*/attitude_estimator', '/**/*', 'auv/attitude_estimator',
        '/other_node']
NAMESPACES = ['/', '/auv', '/a/b']


@pytest.fixture(scope='module')
def rclpy_overrides():
    """Return a function: parameter files, namespace -> the node's overrides in rclpy."""
    import rclpy
    from rclpy.node import Node

    def overrides(files, namespace):
        ctx = rclpy.Context()
        args = ['--ros-args']
        for f in files:
            args += ['--params-file', str(f)]
        rclpy.init(args=args, context=ctx)
        try:
            node = Node('attitude_estimator', namespace=namespace, context=ctx,
                        automatically_declare_parameters_from_overrides=True)
            values = {n: p.value for n, p in node._parameter_overrides.items()}
            node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)
        return values

    return overrides


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize('namespace', NAMESPACES)
def test_node_keys_match_as_in_rclpy(rclpy_overrides, tmp_path, namespace):
    matched = []
    for i, key in enumerate(KEYS):
        f = _write(tmp_path / f'k{i}.yaml', f'{key}:\n  ros__parameters:\n    gyro_noise: 0.5\n')
        live = 'gyro_noise' in rclpy_overrides([f], namespace)
        try:
            offline = 'gyro_noise' in params.merge_parameters([f], namespace=namespace)
        except ValueError as err:
            assert 'has no entry for node' in str(err) and key in str(err)
            offline = False
        assert offline == live, f'key {key!r}, namespace {namespace}: rclpy {live}'
        if live:
            matched.append(key)
    assert '/**' in matched and '/other_node' not in matched


def test_precedence_over_two_files_as_in_rclpy(rclpy_overrides, tmp_path):
    a = _write(tmp_path / 'a.yaml', """
/**:
  ros__parameters: {gyro_noise: 0.1, accel_noise: 0.1, mag_noise: 1.0e-6}
/auv/attitude_estimator:
  ros__parameters: {gyro_noise: 0.2, use_mag: false}
/**/attitude_estimator:
  ros__parameters: {accel_noise: 0.3}
""")
    b = _write(tmp_path / 'b.yaml', """
/**:
  ros__parameters: {gyro_noise: 0.4, use_mag: true, accel_noise: 0.5}
/auv/*:
  ros__parameters: {mag_noise: 3.0e-6}
""")
    for files in ([a, b], [b, a]):
        live = rclpy_overrides(files, '/auv')
        offline = params.merge_parameters(files, namespace='/auv')
        assert offline == live, files


def test_file_for_another_node_is_an_error_naming_its_keys(tmp_path):
    f = _write(tmp_path / 'p.yaml', '/auv/attitude_estimator:\n  ros__parameters:\n'
               '    gyro_noise: 0.5\n/rov/other:\n  ros__parameters: {}\n')
    with pytest.raises(ValueError, match=r'no entry for node /attitude_estimator \(its keys: '
                                         r'/auv/attitude_estimator, /rov/other\)'):
        params.merge_parameters([f])
    assert params.merge_parameters([f], namespace='auv') == {'gyro_noise': 0.5}
    with pytest.raises(ValueError, match="node key '/attitude_\\*'"):
        params.merge_parameters([_write(tmp_path / 'w.yaml',
                                        '/attitude_*:\n  ros__parameters: {}\n')])


def test_replay_refuses_a_file_for_another_namespace(tmp_path, capsys):
    from conftest import BAGS_DIR

    f = _write(tmp_path / 'p.yaml', '/auv/attitude_estimator:\n  ros__parameters:\n'
               '    accel_noise: 0.3\n')
    bag = str(BAGS_DIR / 'seed_reference')
    assert cli.main(['replay', bag, '--params-file', str(f)]) == 2
    assert '/auv/attitude_estimator' in capsys.readouterr().err


def _dump(node_fqn, client_node, executor):
    """Return the parameters of a running node as ``ros2 param dump`` writes them (YAML)."""
    from rclpy.parameter import parameter_value_to_python
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(client_node, node_fqn)
    assert client.wait_for_services(timeout_sec=30.0), 'no parameter services'

    def wait(future):
        deadline = time.monotonic() + 30.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert future.done(), 'parameter service timed out'
        return future.result()

    names = sorted(wait(client.list_parameters()).result.names)
    values = wait(client.get_parameters(names)).values
    tree = {}
    for name, value in zip(names, values):  # ros2param's insert_dict: dots make levels
        *parents, leaf = name.split('.')
        d = tree
        for p in parents:
            d = d.setdefault(p, {})
        d[leaf] = parameter_value_to_python(value)
    return yaml.dump({node_fqn: {'ros__parameters': tree}}, default_flow_style=False)


def test_param_dump_of_the_running_node_loads_in_replay(tmp_path, capsys):
    """Dump the live node through its parameter services; ``estimator replay`` takes it."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from conftest import BAGS_DIR
    from estimator.node import node_class

    start = _write(tmp_path / 'start.yaml', '/**/attitude_estimator:\n  ros__parameters:\n'
                   '    accel_noise: 0.3\n    world_frame: nwu\n    use_mag: false\n')
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    try:
        node = node_class()(context=ctx, namespace=f'/dump_{id(ctx)}',
                            cli_args=['--ros-args', '--params-file', str(start)])
        client = rclpy.create_node('dump_client', context=ctx)
        executor.add_node(node)
        executor.add_node(client)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        text = _dump(node.get_fully_qualified_name(), client, executor)
    finally:
        executor.shutdown()
        rclpy.shutdown(context=ctx)
    dumped = yaml.safe_load(text)
    (fqn, entry), = dumped.items()
    tree = entry['ros__parameters']
    assert {'use_sim_time', 'start_type_description_service'} <= set(tree)
    # An rclcpp node (or a publisher with QoS overriding options) dumps these as well.
    tree['qos_overrides'] = {'/parameter_events': {'publisher': {
        'depth': 1000, 'durability': 'volatile', 'history': 'keep_last',
        'reliability': 'reliable'}}}
    text = yaml.dump(dumped, default_flow_style=False)
    path = _write(tmp_path / 'dump.yaml', text)
    ns = fqn.rsplit('/', 1)[0]
    fs, node_settings = params.load_settings([path], namespace=ns)
    assert fs.accel_noise == 0.3 and fs.world_frame == 'nwu' and fs.use_mag is False
    with pytest.raises(ValueError, match='no entry for node /attitude_estimator'):
        params.load_settings([path])
    bag = str(BAGS_DIR / 'seed_reference')
    code = cli.main(['replay', bag, '--params-file', str(path), '--namespace', ns, '--json'])
    out = capsys.readouterr().out
    assert code == 0, out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary['settings']['accel_noise'] == 0.3
    assert summary['settings']['use_mag'] is False
    assert 'world frame: nwu (from the parameters)' in out
