"""Lint checks of a ROS 2 ament_python package: ament_flake8 and ament_pep257.

Both run the real ament linters from the venv, the way ``ros2 pkg create`` generates
``test/test_flake8.py`` and ``test/test_pep257.py``. ament_flake8 reads its own configuration
(``ament_flake8/configuration/ament_flake8.ini``: 99 columns, single quotes through
flake8-quotes' default, the ament ignore list), not the ``[flake8]`` section of setup.cfg, which
repeats it for a plain ``flake8`` call. A failure lists every problem as ``path:line:col``.

One difference from the ament convention: pep257 error D213 (multi-line summary on the second
line) is ignored. This package's docstrings put the summary on the first line, as PEP 257's
examples and flake8-docstrings' pep257 convention do; every other ament check applies.
"""

import logging
import os
from pathlib import Path

from ament_flake8.main import main_with_errors as flake8_main
from ament_pep257.main import main as pep257_main
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
LINTED = ('estimator', 'test', 'benchmarks', 'setup.py')
PEP257_EXTRA_IGNORE = ['D213']


def _paths():
    """Return the linted paths that exist, relative to the repository."""
    return [p for p in LINTED if (REPO_ROOT / p).exists()]


def _pep257_problems(paths, capsys):
    """Run ament_pep257 on ``paths``; return its exit code and its ``file:line`` problems."""
    logging.getLogger('pydocstyle').setLevel(logging.WARNING)  # no 'Checking file' per file
    capsys.readouterr()
    rc = pep257_main(argv=[*paths, '--add-ignore', *PEP257_EXTRA_IGNORE])
    err = capsys.readouterr().err
    return rc, [line for line in err.splitlines() if line and not line.endswith(' errors')]


@pytest.mark.linter
@pytest.mark.flake8
def test_flake8(monkeypatch):
    monkeypatch.chdir(REPO_ROOT)  # ament_flake8 walks the working directory for AMENT_IGNORE
    rc, errors = flake8_main(argv=_paths())
    assert rc == 0, f'ament_flake8 found {len(errors)} problem(s):\n' + '\n'.join(errors)


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch, capsys):
    monkeypatch.chdir(REPO_ROOT)
    rc, problems = _pep257_problems(_paths(), capsys)
    assert rc == 0, f'ament_pep257 found {len(problems)} problem(s):\n' + '\n'.join(problems)


BAD_SOURCE = '''"""Probe module with one problem of each kind the lint tests must catch."""

QUOTED = "double"
LONG = '{long}'


def probe():
    """Returns nothing (not imperative)."""
'''.format(long='x' * 93)


@pytest.mark.linter
def test_linters_enforce_the_style(tmp_path, monkeypatch, capsys):
    """Check that a 102-column line, double quotes and a bad docstring fail, naming the line."""
    bad = tmp_path / 'bad.py'
    bad.write_text(BAD_SOURCE)
    assert len(BAD_SOURCE.splitlines()[3]) == 102
    monkeypatch.chdir(tmp_path)
    rc, errors = flake8_main(argv=['bad.py'])
    assert rc == 1
    codes = {e.split(' ')[1] for e in errors}
    assert {'Q000', 'E501', 'D401'} <= codes, errors
    assert 'bad.py:3:10: Q000 Double quotes found but single quotes preferred' in errors
    assert 'bad.py:4:100: E501 line too long (102 > 99 characters)' in errors
    rc, problems = _pep257_problems(['bad.py'], capsys)
    assert rc == 1
    assert any(p.startswith('bad.py:8 ') and 'D401' in p for p in problems), problems
    # And a clean file passes both.
    (tmp_path / 'bad.py').unlink()
    good = tmp_path / 'good.py'
    good.write_text('"""Probe module."""\n\nQUOTED = \'single\'\n')
    assert flake8_main(argv=['good.py'])[0] == 0
    assert _pep257_problems(['good.py'], capsys)[0] == 0
    assert os.path.samefile(os.getcwd(), tmp_path)
