"""Replay output errors: a plot or output that cannot be written leaves no output bag."""

from conftest import BAGS_DIR, write_bag_slice
import pytest

from estimator import cli


@pytest.fixture(scope='module')
def small_bag(tmp_path_factory):
    """Return a 3-s slice of the bundled seed bag."""
    return write_bag_slice(BAGS_DIR / 'seed_reference',
                           tmp_path_factory.mktemp('slice') / 'seed_slice', 3.0)


def test_plot_that_cannot_be_written_leaves_no_output_bag(small_bag, tmp_path, capsys):
    out = tmp_path / 'out'
    # Refused before the replay: the plot's folder does not exist.
    code = cli.main(['replay', str(small_bag), '--output', str(out), '--plot',
                     str(tmp_path / 'missing' / 'p.png')])
    assert code == 2 and not out.exists()
    assert 'the folder' in capsys.readouterr().err
    # Fails only when written (a folder in the way): the finished bag is removed again.
    (tmp_path / 'p.png').mkdir()
    code = cli.main(['replay', str(small_bag), '--output', str(out), '--plot',
                     str(tmp_path / 'p.png')])
    err = capsys.readouterr().err
    assert code == 2 and 'cannot write the plot' in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ['p.png']


def test_output_under_a_regular_file_is_a_clear_error(small_bag, tmp_path, capsys):
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    code = cli.main(['replay', str(small_bag), '--output', str(blocker / 'sub' / 'out')])
    err = capsys.readouterr().err
    assert code == 2
    assert f'{blocker} is a file, not a folder' in err and 'File exists' not in err
    code = cli.main(['replay', str(small_bag), '--output', str(tmp_path / 'no' / 'out')])
    assert code == 2 and 'does not exist' in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ['file']
