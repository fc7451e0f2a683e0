"""Interrupted offline jobs: SIGTERM handled as SIGINT, outputs complete or absent.

An output of ``estimator replay`` (its bag) and of ``estimator tune`` (its parameter file) is
written under a temporary name beside it, ``.<name>.partial-<pid>-<random>``, and renamed to
its name only when complete. SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main
thread (SIGTERM as its subclass ``Terminated``), so the same clean-up runs for both: the
temporary output is removed, nothing appears under the output name, and the command exits
with ``128 + signal number`` (130 after SIGINT, 143 after SIGTERM), as a shell reports a
process killed by that signal. A process killed outright (SIGKILL, power loss) cannot clean
up: it leaves only its temporary output, which the next run writing the same output removes
(``remove_stale_partials``; the command prints one line naming it). A temporary output stays
while the process that writes it holds its lock (``flock``): two runs never remove each
other's work.
"""

from contextlib import contextmanager
import errno
import fcntl
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import tempfile
import time

PARTIAL_MARK = '.partial-'
# An unlocked temporary output of a living process is taken as stale after this long (its
# writer takes the lock right after creating it: only a reused process id is that old).
STALE_AGE_S = 10.0
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM
_HANDLED = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread; a ``KeyboardInterrupt``, so SIGINT's clean-up runs."""


def _raise_terminated(signum, frame):
    raise Terminated(f'terminated by signal {signum}')


def handle_sigterm():
    """Make SIGTERM raise ``Terminated`` in the main thread; return the previous handler.

    Outside the main thread nothing changes (and None is returned).
    """
    try:
        return signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread: the default action stays
        return None


def restore_sigterm(previous):
    """Put back the SIGTERM handler ``handle_sigterm`` replaced (None: nothing to do)."""
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def stop_process(proc, timeout=10.0):
    """Stop a child process with SIGINT, killing it when it has not exited ``timeout`` s later.

    :param proc: a ``subprocess.Popen`` (one that has already exited is only waited for).
    :param timeout: s to wait for the exit after SIGINT.
    :returns: ``(exit code, killed)``: killed is True when SIGKILL was needed.
    """
    proc.send_signal(signal.SIGINT)  # Popen sends nothing once the process has exited
    try:
        return proc.wait(timeout=timeout), False
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(), True


def exit_code(exc):
    """Return the exit code of an interrupted command: 143 after SIGTERM, else 130.

    :param exc: the ``KeyboardInterrupt`` (or ``Terminated``) that stopped the command.
    """
    return EXIT_SIGTERM if isinstance(exc, Terminated) else EXIT_SIGINT


@contextmanager
def signals_deferred():
    """Hold SIGINT and SIGTERM back for the block (they are delivered when it ends).

    For the few steps that turn a complete temporary output into the output, or remove a
    temporary one: a signal in the middle of them would leave either half done.
    """
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _HANDLED)
    except (AttributeError, OSError, ValueError):  # pragma: no cover - no pthread_sigmask
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def partial_prefix(path):
    """Return the name prefix of the temporary outputs of ``path``: ``.<name>.partial-``.

    :param path: the output (file or folder).
    """
    return f'.{Path(path).name}{PARTIAL_MARK}'


def _lock(fd):
    """Take the exclusive lock of an open temporary output; return False when it is held."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


class Partial:
    """A temporary output beside ``path``, created and locked; ``path`` itself is untouched.

    :param path: the output it stands for (a file or a folder).
    :param folder: create a folder (for a bag) instead of a file.
    """

    def __init__(self, path, folder=False, suffix=''):
        self.target = Path(path)
        parent = self.target.parent
        prefix = f'{partial_prefix(self.target)}{os.getpid()}-'
        if folder:
            self.path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
            self.fd = os.open(self.path, os.O_RDONLY)
        else:
            self.fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=parent)
            self.path = Path(name)
        _lock(self.fd)

    def release(self):
        """Drop the lock (after the output was renamed or removed)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def remove(self):
        """Remove the temporary output and drop its lock."""
        with signals_deferred():
            _remove(self.path)
            self.release()


def _remove(path):
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _pid_of(path, prefix):
    """Return the writer's process id in a temporary output's name, or None."""
    head = path.name[len(prefix):].split('-', 1)[0]
    return int(head) if head.isdigit() else None


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_partials(path):
    """Return the temporary outputs of ``path`` that no running writer holds.

    One is stale when its lock is free and its writer (the process id in its name) is gone
    (or the name has no id, or it is older than ``STALE_AGE_S``: a reused id).

    :param path: the output (file or folder).
    :returns: list of ``(temporary path, writer's process id or None)``.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path('.')
    prefix = partial_prefix(path)
    if not parent.is_dir():
        return []
    out = []
    for p in sorted(parent.iterdir()):
        if not p.name.startswith(prefix):
            continue
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue
        try:
            if not _lock(fd):
                continue  # a running writer holds it
            pid = _pid_of(p, prefix)
            age = time.time() - os.fstat(fd).st_mtime
            if pid is None or not _alive(pid) or age > STALE_AGE_S:
                out.append((p, pid))
        finally:
            os.close(fd)
    return out


def remove_stale_partials(path, prog=None):
    """Remove the stale temporary outputs of ``path`` (``stale_partials``); return them.

    :param path: the output (file or folder).
    :param prog: when given, print one line per removed output on stderr, ``<prog>: ...``.
    :returns: list of the removed temporary paths.
    """
    removed = []
    for p, pid in stale_partials(path):
        with signals_deferred():
            _remove(p)
        removed.append(p)
        if prog is not None:
            who = f' (process {pid})' if pid is not None else ''
            print(f'{prog}: removed {p}, the partial output of an interrupted run{who}',
                  file=sys.stderr)
    return removed


@contextmanager
def output_file(path, prog=None):
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block ends well.

    On an exception (``KeyboardInterrupt``, SIGTERM's ``Terminated`` included) the temporary
    file is removed and ``path`` is as it was; the rename itself is not interrupted
    (``signals_deferred``). Stale temporary files of ``path`` are removed first
    (``remove_stale_partials``). The temporary name ends like ``path`` (its suffix), so a
    writer that picks the format from the name (matplotlib) picks the same.

    :param path: the output file (replaced when it exists).
    :param prog: the command name for the line about a removed stale temporary file.
    """
    path = Path(path)
    remove_stale_partials(path, prog)
    part = Partial(path, suffix=path.suffix)
    try:
        yield part.path
        with signals_deferred():
            os.chmod(part.path, 0o666 & ~_umask())
            os.replace(part.path, path)
            part.release()
    except BaseException:
        part.remove()
        raise


def write_text(path, text, prog=None):
    """Write a text file under a temporary name and rename it: complete or not there at all.

    :param path: the output file (replaced when it exists); see ``output_file``.
    :param text: its content (UTF-8).
    :param prog: the command name for the line about a removed stale temporary file.
    """
    with output_file(path, prog) as tmp:
        with open(tmp, 'w', encoding='utf-8') as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask
