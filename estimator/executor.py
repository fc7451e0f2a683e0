"""Run many small tasks on a local process pool or a Ray cluster, behind one interface.

``estimator evaluate`` and ``estimator tune`` cut their work into tasks of one bag each (a bag
path and a batch of parameter sets or settings; the bag is read where it is, by the worker),
whose results are small arrays or dicts. ``make_executor`` gives

- ``LocalExecutor``: a pool of ``workers`` processes (default: every core), or the calling
  process itself for one worker. A worker that dies (killed, out of memory) breaks the pool;
  the pool is then started again and the unfinished tasks run again, up to ``retries`` times.
- ``RayExecutor``: the same tasks as Ray tasks on a running cluster (``address``: ``auto`` or
  ``host:port`` of ``ray start --head``) or on a Ray instance started here (``local``). Ray
  runs a task again when its worker dies (``max_retries``); an exception raised by the task
  itself is not retried but raised here. Ray is an optional extra (``pip install .[cluster]``):
  it is imported only by ``RayExecutor``, never by the node.

A task's function must be a module-level function (it is sent to the workers by reference)
and must give the same result wherever it runs: the results come back in task order, so the
output does not depend on the executor or the number of workers.
"""

from concurrent.futures import ProcessPoolExecutor, wait, FIRST_COMPLETED
from concurrent.futures.process import BrokenProcessPool
import gc
import os
import signal
import socket

from estimator.malloc import keep_freed_memory

# How often a task whose worker died is run again.
RETRIES = 3


class ExecutorError(RuntimeError):
    """The executor cannot run (Ray missing or unreachable) or a task failed for good."""


def default_workers():
    """Return the number of cores this process may use (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def _worker_init():
    """Prepare a pool worker: signals as below, and ``malloc.keep_freed_memory``.

    Ctrl-C is left to the calling process, which stops the pool (no traceback per worker).
    SIGTERM gets its default action back: a forked worker inherits the calling process's
    handler (``estimator.interrupt``: SIGTERM as an exception), with which ``terminate()``
    would not stop it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    keep_freed_memory()


class LocalExecutor:
    """Run tasks in a pool of processes on this machine (in this process for one worker).

    :param workers: processes (None: every core; 1: in the calling process, no pool).
    :param retries: how often tasks run again after a worker of the pool died.
    """

    def __init__(self, workers=None, retries=RETRIES):
        workers = default_workers() if workers is None else int(workers)
        if workers < 1:
            raise ValueError(f'workers must be >= 1, got {workers}')
        if retries < 0:
            raise ValueError(f'retries must be >= 0, got {retries}')
        self.workers = workers
        self.retries = retries
        self.restarts = 0
        self._pool = None

    def start(self):
        """Start the pool's processes now (nothing for one worker); ``map`` would otherwise.

        Call it early (e.g. before reading settings) so that the forks are not in the timed
        part of the work; the processes are forked with the calling process's objects frozen
        out of the garbage collector (``gc.freeze``), so that a worker's full collections do
        not walk (and copy-on-write fault in) the objects it inherited.
        """
        if self.workers > 1:
            self._get_pool()

    def describe(self):
        """Return a short description, e.g. ``2 local processes``."""
        return 'this process' if self.workers == 1 else f'{self.workers} local processes'

    def map(self, fn, tasks, on_result=None):
        """Run ``fn(*task)`` for every task; return the results in task order.

        :param fn: a module-level function.
        :param tasks: sequence of argument tuples.
        :param on_result: called as ``on_result(index, result)`` when a task has finished
            (in the order they finish).
        :raises ExecutorError: when workers kept dying after ``retries`` restarts of the pool.
        """
        tasks = list(tasks)
        results = [None] * len(tasks)
        if self.workers == 1:
            for i, t in enumerate(tasks):
                results[i] = fn(*t)
                if on_result is not None:
                    on_result(i, results[i])
            return results
        try:
            return self._map_pool(fn, tasks, results, on_result)
        except BaseException:  # Ctrl-C or a task's error: stop the workers, do not wait
            self._discard_pool(terminate=True)
            raise

    def _map_pool(self, fn, tasks, results, on_result):
        todo = list(range(len(tasks)))
        failures = 0
        while todo:
            pool = self._get_pool()
            futures = {pool.submit(fn, *tasks[i]): i for i in todo}
            broken = False
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    try:
                        res = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    i = futures[fut]
                    results[i] = res
                    todo.remove(i)
                    if on_result is not None:
                        on_result(i, res)
            if broken:
                self._discard_pool()
                failures += 1
                self.restarts += 1
                if failures > self.retries:
                    raise ExecutorError(f'a worker process died {failures} times; '
                                        f'{len(todo)} task(s) not done')
        return results

    def _get_pool(self):
        if self._pool is None:
            gc.collect()
            gc.freeze()
            try:
                pool = ProcessPoolExecutor(self.workers, initializer=_worker_init)
                # With the fork start method the first submit forks every worker, there and
                # then; a worker that dies breaks the futures of map, which retries.
                pool.submit(os.getpid)
            finally:
                gc.unfreeze()
            self._pool = pool
        return self._pool

    def _discard_pool(self, terminate=False):
        if self._pool is not None:
            if terminate:  # the running tasks' results are not wanted
                for proc in list(getattr(self._pool, '_processes', {}).values()):
                    proc.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def close(self):
        """Stop the pool's processes."""
        self._discard_pool()


def import_ray():
    """Return the ``ray`` module, or raise ``ExecutorError`` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ExecutorError(f'--ray needs the Ray package, which is not installed ({err}); '
                            "install the cluster extra: pip install '.[cluster]'") from None
    return ray


def _check_reachable(address, timeout_s=10.0):
    """Raise ``ExecutorError`` unless a TCP connection to ``host:port`` opens in time.

    (``ray.init`` would retry an unreachable head for minutes.)
    """
    host, _, port = address.removeprefix('ray://').rpartition(':')
    try:
        port = int(port)
    except ValueError:
        raise ExecutorError(f'--ray: {address} is not auto, local or host:port') from None
    try:
        socket.create_connection((host or 'localhost', port), timeout=timeout_s).close()
    except OSError as err:
        raise ExecutorError(f'cannot reach the Ray head at {address}: {err}') from None


class RayExecutor:
    """Run tasks as Ray tasks, one CPU each, on a Ray cluster.

    :param address: ``auto`` (the cluster this machine belongs to), ``host:port`` of the head
        node, or ``local`` (start a Ray instance here with ``workers`` CPUs). When Ray is
        initialised in this process already, that instance is used and ``address`` ignored.
    :param workers: CPUs of a ``local`` instance (None: every core).
    :param retries: how often Ray runs a task again after its worker died.
    :raises ExecutorError: when Ray is not installed or the cluster cannot be reached.
    """

    def __init__(self, address='auto', workers=None, retries=RETRIES):
        if not address:
            raise ValueError('the Ray address must be auto, local or host:port')
        if retries < 0:
            raise ValueError(f'retries must be >= 0, got {retries}')
        self.ray = import_ray()
        self.retries = retries
        self._started = False
        if not self.ray.is_initialized():
            kwargs = {'include_dashboard': False, 'log_to_driver': False}
            if address not in ('auto', 'local'):
                _check_reachable(address)
            try:
                if address == 'local':
                    self.ray.init(num_cpus=workers or default_workers(), **kwargs)
                else:
                    self.ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise ExecutorError(f'cannot connect to the Ray cluster at {address}: '
                                    f'{" ".join(str(err).split())}') from None
            self._started = True
        self._remote = {}

    def start(self):
        """Do nothing: Ray starts its workers itself (the interface of ``LocalExecutor``)."""

    def describe(self):
        """Return a short description with the cluster's CPU count."""
        cpus = int(self.ray.cluster_resources().get('CPU', 0))
        return f'Ray cluster ({cpus} CPUs)'

    def map(self, fn, tasks, on_result=None):
        """Run ``fn(*task)`` for every task as a Ray task; return the results in task order.

        :param fn: a module-level function (importable on every node).
        :param tasks: sequence of argument tuples.
        :param on_result: called as ``on_result(index, result)`` as tasks finish.
        :raises ExecutorError: when a task's worker kept dying (``retries`` exhausted).
        """
        ray = self.ray
        remote = self._remote.get(fn)
        if remote is None:
            remote = ray.remote(num_cpus=1, max_retries=self.retries)(fn)
            self._remote[fn] = remote
        refs = [remote.remote(*t) for t in tasks]
        try:
            return self._gather(refs, on_result)
        except BaseException:  # Ctrl-C or a failed task: the other tasks are not wanted
            for r in refs:
                ray.cancel(r)
            raise

    def _gather(self, refs, on_result):
        ray = self.ray
        index = {ref: i for i, ref in enumerate(refs)}
        results = [None] * len(refs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    res = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    cause = getattr(err, 'cause', None)
                    if isinstance(cause, Exception):
                        raise cause from None
                    raise ExecutorError(f'a Ray task failed: {err}') from None
                except ray.exceptions.RayError as err:  # worker died more than retries times
                    raise ExecutorError('a Ray task failed for good: '
                                        f'{" ".join(str(err).split())[:300]}') from None
                results[index[ref]] = res
                if on_result is not None:
                    on_result(index[ref], res)
        return results

    def close(self):
        """Disconnect from Ray when this executor connected (or started it)."""
        if self._started:
            self.ray.shutdown()
            self._started = False


def make_executor(workers=None, ray_address=None):
    """Return a ``RayExecutor`` for ``ray_address``, else a ``LocalExecutor``.

    :param workers: local processes (None: every core), or a ``local`` Ray instance's CPUs.
    :param ray_address: None (local pool), ``auto``, ``local`` or ``host:port``.
    """
    if workers is not None and workers < 1:
        raise ValueError(f'--workers must be >= 1, got {workers}')
    if ray_address:
        return RayExecutor(ray_address, workers)
    return LocalExecutor(workers)


def add_arguments(parser):
    """Add ``--workers N`` and ``--ray ADDRESS`` (shared by evaluate and tune)."""
    parser.add_argument('--workers', type=int, default=None, metavar='N',
                        help='local worker processes (default: every core; 1: no pool)')
    parser.add_argument('--ray', metavar='ADDRESS', default=None,
                        help='run the tasks on a Ray cluster: auto, host:port of its head, '
                             'or local (a Ray instance on this machine with --workers CPUs); '
                             "needs pip install '.[cluster]'")
