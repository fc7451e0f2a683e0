"""The README's commands work as written: every command of every ```bash block is run here.

Each command (continuation lines joined, comments dropped) runs in the repository with bash,
paths under ``/tmp/`` moved into a temporary folder. Commands that cannot run here are listed
in ``NOT_RUN`` with the reason; of those that start a Python program, the program's ``--help``
is run instead and every option the README passes must be in it. Commands on BROAD data are
skipped when the data is absent. A new command in the README runs by default.
"""

import os
from pathlib import Path
import re
import shlex
import subprocess
import sys

from conftest import BROAD_DIR, REPO_ROOT
import pytest

README = REPO_ROOT / 'README.md'
VENV_BIN = REPO_ROOT / '.venv' / 'bin'

# Command prefix -> why the test does not run it (checked: at least one README command each).
NOT_RUN = {
    'make test': 'it is this test suite',
    'make run': 'plays the 120-s bag at the recorded rate (2 minutes); the command make would '
                "run is checked against the demo's --help",
    'colcon build': 'needs a ROS 2 installation (test_packaging.py runs colcon build itself)',
    'source install/setup.bash': 'needs the colcon install tree of a ROS 2 workspace',
    'rosdep install': 'needs rosdep and a ROS 2 installation (test_packaging.py checks '
                      'package.xml against the imports)',
    'ros2 run': 'the ros2 command line is not installed here (test_packaging.py runs the '
                'installed executables)',
    'ros2 launch': 'launch_ros is not installed here (test_launch.py starts the node with the '
                   "launch file's arguments)",
    '.venv/bin/estimator tune': 'a search over BROAD takes minutes (test_tune.py runs the tuner)',
    'ray start': 'starts a Ray cluster across machines (test_fleet.py runs a local Ray '
                 'instance)',
    '.venv/bin/estimator evaluate "$FLEET"': 'needs a Ray cluster and a folder of bags on '
                                             'every machine (test_fleet.py runs evaluate on '
                                             'a local Ray instance)',
    '.venv/bin/python benchmarks/': 'a benchmark (minutes, prints timings); its options are '
                                    'checked against its --help',
}
# Commands that need the BROAD data (skipped when it is absent).
BROAD_MARK = '../shared/data/broad'


def readme_commands(text):
    """Return the commands of the ```bash blocks of a Markdown text, in order.

    :param text: the Markdown source.
    :returns: one string per command, continuation lines joined, comments removed.
    """
    commands = []
    for block in re.findall(r'^```bash\n(.*?)^```', text, re.M | re.S):
        joined = re.sub(r'\\\n\s*', ' ', block)
        for line in joined.splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens:
                commands.append(' '.join(line.split('#')[0].split()))
    return commands


def _reason_not_run(command):
    for prefix, reason in NOT_RUN.items():
        if command.startswith(prefix):
            return prefix, reason
    return None, None


COMMANDS = readme_commands(README.read_text(encoding='utf-8'))


def test_readme_has_commands_and_every_exception_is_used():
    assert len(COMMANDS) >= 10, COMMANDS
    unused = [p for p in NOT_RUN if not any(c.startswith(p) for c in COMMANDS)]
    assert not unused, f'NOT_RUN lists prefixes no README command has: {unused}'


def _env():
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', '59')
    return env


def _option_tokens(command):
    """Return the ``--option`` names a command passes (``[--opt]`` included)."""
    return sorted({t.strip('[]').split('=')[0] for t in shlex.split(command)
                   if t.strip('[]').startswith('--')})


def _help_command(command):
    """Return the command's program (and subcommand) with ``--help``."""
    tokens = shlex.split(command)
    head = tokens[:3] if tokens[1:2] == ['-m'] else []  # python -m module
    for t in tokens[len(head):]:
        if t.startswith('-') or t.startswith('['):
            break
        head.append(t)
    return head + ['--help']


def _make_dry_run(command):
    """Return the demo command ``make run`` would run (``make -n``), relative to the repo."""
    result = subprocess.run(shlex.split(command) + ['-n'], cwd=REPO_ROOT, env=_env(),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    lines = [x for x in result.stdout.splitlines() if 'estimator.demo' in x]
    assert lines, f'make -n run runs no estimator.demo:\n{result.stdout}'
    return lines[-1]


@pytest.mark.parametrize('command', COMMANDS)
def test_readme_command(command, tmp_path):
    """Run one README command (or, for one listed in NOT_RUN, check its options)."""
    if '.venv/bin/' in command and Path(sys.executable).parent != VENV_BIN:
        pytest.skip('not run from the repository venv (make test)')
    if BROAD_MARK in command and not BROAD_DIR.is_dir():
        pytest.skip('the BROAD data is absent')
    prefix, reason = _reason_not_run(command)
    if prefix == 'make run':
        command = _make_dry_run(command)
    if prefix is not None:
        if not command.startswith('.venv/bin/'):
            pytest.skip(f'not run: {reason}')
        result = subprocess.run(_help_command(command), cwd=REPO_ROOT, env=_env(),
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, f'{_help_command(command)}:\n{result.stderr}'
        missing = [o for o in _option_tokens(command) if o not in result.stdout]
        assert not missing, f'{command}: options {missing} are not in its --help'
        pytest.skip(f'options checked, not run: {reason}')
    tmp_command = command.replace('/tmp/', f'{tmp_path}/')
    result = subprocess.run(['bash', '-c', f'set -eo pipefail; {tmp_command}'], cwd=REPO_ROOT,
                            env=_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, \
        f'{command}\nexit {result.returncode}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}'
    for path in re.findall(r'/tmp/\S+', command):
        assert Path(path.replace('/tmp/', f'{tmp_path}/')).exists(), \
            f'{command}: {path} was not written'


def test_readme_commands_are_parsed():
    text = ('x\n```bash\nfoo a \\\n    b   # note\n# only a comment\n\nbar\n```\n'
            '```\nnot bash\n```\n')
    assert readme_commands(text) == ['foo a b', 'bar']


def test_venv_scripts_tool_writes_working_wrappers(tmp_path):
    """``tools/venv_scripts.py`` (make venv) writes a runnable wrapper per entry point."""
    tool = REPO_ROOT / 'tools' / 'venv_scripts.py'
    result = subprocess.run([sys.executable, str(tool), 'estimator', str(tmp_path / 'bin')],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for name in ('attitude_estimator', 'estimator'):
        exe = tmp_path / 'bin' / name
        assert os.access(exe, os.X_OK), f'{exe} not written'
        run = subprocess.run([str(exe), '--help'], capture_output=True, text=True, timeout=60,
                             env=_env())
        assert run.returncode == 0 and f'usage: {name}' in run.stdout, run.stderr
    bad = subprocess.run([sys.executable, str(tool), 'no-such-distribution', str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'not installed' in bad.stderr
