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
# rosdep keys of the Python libraries the node needs.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml'}
COPY_IGNORE = shutil.ignore_patterns('.venv', 'build', 'install', 'log', '.git', '.pytest_cache',
                                     '__pycache__', '*.egg-info', 'out')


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
            if _is_ros(module):
                if module not in exec_depends:
                    problems.append(f'{path.name}: ROS package {module} is no exec_depend')
                continue
            dists = _distributions().get(module)
            assert dists, f'{path.name} imports {module}, which is not installed'
            if not any(re.search(rf'^{re.escape(d.lower())}[=\[<>]', requirements, re.M)
                       for d in dists):
                problems.append(f'{path.name}: {module} ({dists[0]}) not in requirements.txt')
    assert not problems, '\n'.join(problems)


def test_node_needs_only_declared_dependencies():
    """Check that what ``attitude_estimator`` imports is all in package.xml (rosdep keys)."""
    exec_depends = {e.text for e in _package_xml().findall('exec_depend')}
    seen, todo, needed = set(), ['node'], set()
    while todo:
        name = todo.pop()
        if name in seen or not (REPO_ROOT / PACKAGE / f'{name}.py').exists():
            continue
        seen.add(name)
        source = (REPO_ROOT / PACKAGE / f'{name}.py').read_text()
        todo.extend(re.findall(rf'^\s*(?:from {PACKAGE}\.|from {PACKAGE} import |import '
                               rf'{PACKAGE}\.)(\w+)', source, re.M))
        needed |= _third_party_imports(REPO_ROOT / PACKAGE / f'{name}.py') - {PACKAGE}
    missing = sorted(m for m in needed
                     if (m if _is_ros(m) else ROSDEP_KEYS.get(m, f'<no rosdep key: {m}>'))
                     not in exec_depends)
    assert not missing, f'the node imports {missing} (modules {sorted(seen)})'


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
