"""Packaging checks: package.xml, declared dependencies, and a real ``colcon build``.

The colcon build runs on a copy of the repository in a temporary folder, so that nothing is
written into the checkout, and installs there; the executables that ``ros2 run estimator
attitude_estimator`` and ``estimator`` start are then run from that install tree.
"""

import ast
import functools
import importlib.metadata
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
PACKAGE = 'estimator'

# exec_depends the package must declare (the node's run-time needs on a ROS 2 Jazzy system).
REQUIRED_EXEC_DEPENDS = {
    'rclpy', 'rcl_interfaces', 'sensor_msgs', 'geometry_msgs', 'diagnostic_msgs', 'std_msgs',
    'std_srvs', 'python3-numpy', 'python3-yaml',
}
# rosdep keys of the Python libraries (not ROS packages) the executables import.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml', 'rosbags': 'python3-rosbags-pip',
               'matplotlib': 'python3-matplotlib', 'tqdm': 'python3-tqdm'}
# ROS packages imported only where they are optional, so not installed here (pip wheels).
NOT_INSTALLED_ROS = {'tf2_msgs': 'publish_tf only; refused with a clear error without it',
                     'launch': 'the launch file', 'launch_ros': 'the launch file'}
# Python libraries without a rosdep key, imported only inside the functions of an optional
# feature that says what to install when they are missing (README: pip-only dependencies).
PIP_ONLY_OPTIONAL = {'optuna': 'estimator tune --search optuna (requirements.txt)',
                     'ray': "estimator evaluate/tune --ray (pip install '.[cluster]')",
                     'zstandard': "the replay's faster zstd (requirements.txt); without it "
                                  "rosbags' zstd module, the same result"}


COPY_IGNORE = shutil.ignore_patterns('.venv', 'build', 'install', 'log', '.git', '.pytest_cache',
                                     '__pycache__', '*.egg-info', 'out', '*.so')


def _package_xml():
    return ElementTree.parse(REPO_ROOT / 'package.xml').getroot()


def test_package_xml_format_3():
    root = _package_xml()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == PACKAGE
    assert root.findtext('export/build_type') == 'ament_python'
    assert root.findtext('license') and root.find('maintainer').get('email')
    setup_py = (REPO_ROOT / 'setup.py').read_text()
    version = re.search(r"version='([^']+)'", setup_py).group(1)
    assert root.findtext('version') == version, 'package.xml and setup.py versions differ'
    exec_depends = {e.text for e in root.findall('exec_depend')}
    missing = REQUIRED_EXEC_DEPENDS - exec_depends
    assert not missing, f'package.xml lacks exec_depend {sorted(missing)}'
    test_depends = {e.text for e in root.findall('test_depend')}
    assert {'ament_flake8', 'ament_pep257', 'python3-pytest'} <= test_depends


def _third_party_imports(path):
    """Return the top-level names of the non-stdlib modules ``path`` imports, and our own."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split('.')[0])
    return {n for n in names if n not in sys.stdlib_module_names}


@functools.lru_cache(maxsize=None)
def _distributions():
    """Return ``{top-level module: [distribution names]}`` of the installed packages."""
    return importlib.metadata.packages_distributions()


def _is_ros(module):
    return any(d.startswith('ros-') for d in _distributions().get(module, []))


def test_every_import_is_declared():
    """Check ROS imports against package.xml and the other libraries against requirements.txt.

    Ray, the optional cluster extra, is in requirements-cluster.txt (and setup.py's extras).
    """
    exec_depends = {e.text for e in _package_xml().findall('exec_depend')}
    requirements = ''.join((REPO_ROOT / name).read_text() for name in (
        'requirements.txt', 'requirements-cluster.txt')).lower().replace('_', '-')
    problems = []
    for path in sorted((REPO_ROOT / PACKAGE).glob('*.py')):
        for module in sorted(_third_party_imports(path) - {PACKAGE}):
            if _is_ros(module) or module in NOT_INSTALLED_ROS:
                if module not in exec_depends:
                    problems.append(f'{path.name}: ROS package {module} is no exec_depend')
                continue
            dists = _distributions().get(module)
            assert dists, f'{path.name} imports {module}, which is not installed'
            if not any(re.search(rf'^{re.escape(d.lower())}[=\[<>]', requirements, re.M)
                       for d in dists):
                problems.append(f'{path.name}: {module} ({dists[0]}) not in requirements.txt')
    assert not problems, '\n'.join(problems)


def _entry_point_modules():
    """Return the modules of the console_scripts of setup.py (``name = module:function``)."""
    tree = ast.parse((REPO_ROOT / 'setup.py').read_text())
    specs = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
             and isinstance(n.value, str) and re.match(r'^\w+ = [\w.]+:\w+$', n.value)]
    assert specs, 'setup.py declares no console_scripts'
    return {spec.split(' = ')[1].split(':')[0] for spec in specs}


def _own_imports(path):
    """Return the names of the package's modules ``path`` imports, anywhere in it.

    Besides import statements, the module names of ``SUBCOMMANDS``-style strings
    (``'estimator.replay'``, imported with importlib) count.
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split('.')[1] for a in node.names
                         if a.name.startswith(PACKAGE + '.'))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == PACKAGE:
                names.update(a.name for a in node.names)
            elif node.module.startswith(PACKAGE + '.'):
                names.add(node.module.split('.')[1])
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = re.fullmatch(rf'{PACKAGE}\.(\w+)', node.value)
            if m:
                names.add(m.group(1))
    return names


def _closure(start):
    """Return ``(modules, third-party imports)`` reachable from the modules ``start``."""
    seen, todo, needed = set(), [m.split('.')[1] for m in start], set()
    while todo:
        name = todo.pop()
        path = REPO_ROOT / PACKAGE / f'{name}.py'
        if name in seen or not path.exists():
            continue
        seen.add(name)
        todo.extend(_own_imports(path))
        needed |= _third_party_imports(path) - {PACKAGE}
    return seen, needed


def _rosdep_key(module):
    if module in NOT_INSTALLED_ROS or _is_ros(module):
        return module
    return ROSDEP_KEYS.get(module, f'<no rosdep key: {module}>')


def test_every_executable_needs_only_declared_dependencies():
    """Check the import closure of every entry point (and the launch file) against package.xml."""
    exec_depends = {e.text for e in _package_xml().findall('exec_depend')}
    modules, needed = _closure(_entry_point_modules())
    assert {'node', 'cli', 'replay', 'plot', 'bag', 'tune'} <= modules, modules
    needed |= _third_party_imports(REPO_ROOT / 'launch' / 'attitude_estimator.launch.py')
    missing = sorted(f'{m} ({_rosdep_key(m)})' for m in needed - set(PIP_ONLY_OPTIONAL)
                     if _rosdep_key(m) not in exec_depends)
    assert not missing, f'package.xml lacks exec_depend for {missing} (modules {sorted(modules)})'
    for module in needed - set(NOT_INSTALLED_ROS) - set(PIP_ONLY_OPTIONAL):
        assert _is_ros(module) or module in ROSDEP_KEYS, f'{module}: add its rosdep key'


def test_closure_check_sees_lazy_imports(tmp_path):
    """The closure follows imports inside functions and importlib names (a check that bites)."""
    modules, needed = _closure({'estimator.cli'})
    assert 'matplotlib' in needed  # plot.py imports it inside a function
    assert 'rosbags' in needed and 'tqdm' in needed


@pytest.mark.parametrize('blocked', ['matplotlib', 'rosbags', 'tqdm'])
def test_estimator_help_without_an_optional_library(blocked, tmp_path):
    """``estimator --help`` works without the library; a command that needs it says so."""
    code = ('import sys\n'
            f'sys.modules[{blocked!r}] = None\n'
            'from estimator.cli import main\n'
            'sys.exit(main(sys.argv[1:]))\n')
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    result = subprocess.run([sys.executable, '-c', code, '--help'], capture_output=True,
                            text=True, timeout=60, env=env)
    assert result.returncode == 0 and 'replay' in result.stdout, result.stderr
    assert 'Traceback' not in result.stderr
    if blocked == 'tqdm':  # only the progress bar needs it (on a terminal)
        return
    args = ['replay', str(REPO_ROOT / 'bags' / 'seed_reference'), '--plot',
            str(tmp_path / 'x.png'), '--output', str(tmp_path / 'out')]
    result = subprocess.run([sys.executable, '-c', code] + args, capture_output=True,
                            text=True, timeout=120, env=env)
    assert 'Traceback' not in result.stderr, result.stderr
    assert not (tmp_path / 'out').exists() and not (tmp_path / 'x.png').exists()
    assert result.returncode == 2
    assert f'needs the Python package {blocked}' in result.stderr
    assert ROSDEP_KEYS[blocked] in result.stderr


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build the package with colcon from a copy of the repository; return the install base."""
    colcon = VENV_BIN / 'colcon'
    if not colcon.exists():
        pytest.skip(f'colcon is not installed beside {sys.executable}')
    tmp = tmp_path_factory.mktemp('colcon')
    src = tmp / 'src' / PACKAGE
    shutil.copytree(REPO_ROOT, src, ignore=COPY_IGNORE)
    env = dict(os.environ, PATH=f'{VENV_BIN}{os.pathsep}{os.environ.get("PATH", "")}')
    cmd = [str(colcon), '--log-base', str(tmp / 'log'), 'build',
           '--base-paths', str(tmp / 'src'), '--build-base', str(tmp / 'build'),
           '--install-base', str(tmp / 'install'), '--event-handlers', 'console_direct-']
    result = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, f'colcon build failed:\n{result.stdout}\n{result.stderr}'
    assert sorted(p.name for p in src.iterdir()) == sorted(
        p.name for p in REPO_ROOT.iterdir() if not COPY_IGNORE(str(REPO_ROOT), [p.name])), \
        'colcon wrote into the source tree'
    return tmp / 'install'


def _installed_env(install):
    """Return the environment ``source install/setup.bash`` gives for this package."""
    site = sorted((install / PACKAGE / 'lib').glob('python3*/site-packages'))
    assert site, 'no site-packages in the install tree'
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(site[0]), env.get('PYTHONPATH')]))
    env['AMENT_PREFIX_PATH'] = str(install / PACKAGE)
    return env, site[0]


def test_install_tree(colcon_install):
    share = colcon_install / PACKAGE / 'share'
    assert (share / PACKAGE / 'package.xml').read_text() == (REPO_ROOT / 'package.xml').read_text()
    assert (share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    yamls = sorted(p.name for p in (REPO_ROOT / 'config').glob('*.yaml'))
    assert yamls, 'config/ has no parameter file'
    assert sorted(p.name for p in (share / PACKAGE / 'config').glob('*.yaml')) == yamls
    assert (share / PACKAGE / 'launch' / 'attitude_estimator.launch.py').is_file()
    for name in ('attitude_estimator', 'estimator'):
        exe = colcon_install / PACKAGE / 'lib' / PACKAGE / name
        assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing or not executable'


@pytest.mark.parametrize('name', ['attitude_estimator', 'estimator'])
def test_installed_executables_run(colcon_install, name):
    """Run ``lib/estimator/<name> --help`` (what ``ros2 run estimator <name>`` starts)."""
    env, site = _installed_env(colcon_install)
    where = subprocess.run([sys.executable, '-c', 'import estimator; print(estimator.__file__)'],
                           env=env, capture_output=True, text=True, timeout=60, cwd=site.parent)
    assert Path(where.stdout.strip()).is_relative_to(site), 'the installed copy is not used'
    exe = colcon_install / PACKAGE / 'lib' / PACKAGE / name
    result = subprocess.run([str(exe), '--help'], env=env, capture_output=True, text=True,
                            timeout=60, cwd=colcon_install)
    assert result.returncode == 0, f'{name} --help exited {result.returncode}:\n{result.stderr}'
    assert f'usage: {name}' in result.stdout


def test_installed_tree_has_the_compiled_kernel(colcon_install):
    """The colcon build compiles the filter kernel and the installed package imports it."""
    env, site = _installed_env(colcon_install)
    code = ('from estimator.filter import kernel; print(kernel._kernel.__file__); '
            'print(kernel.KernelFilter().M)')
    result = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                            text=True, timeout=60, cwd=site.parent)
    assert result.returncode == 0, result.stderr
    path, m = result.stdout.split()
    assert Path(path).is_relative_to(site) and m == '1'
