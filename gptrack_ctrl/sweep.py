"""Run independent tasks in parallel: local processes or a Dask cluster, through one code path.

A sweep is a function and a list of keyword-argument dicts. :func:`make_executor` gives a
:class:`concurrent.futures.Executor` (a spawn-context process pool, an in-process executor for ``jobs=1``, or
the executor of a ``dask.distributed`` client), and :func:`run_tasks` submits ``fn(**task)`` for every task,
shows a progress bar as they complete and returns the results in task order::

    with make_executor(jobs=2) as ex:                            # two local processes
        results = run_tasks(fit_one, tasks, ex)
    with make_executor(scheduler="tcp://10.0.0.5:8786") as ex:   # a running Dask scheduler
        results = run_tasks(fit_one, tasks, ex)

For local processes ``fn`` must be picklable by reference (a module-level function of an importable module, or
of the script being run); Dask pickles with cloudpickle. The Dask path needs the ``sweep`` extra
(``pip install "gptrack-ctrl[sweep]"``).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

from tqdm.auto import tqdm

__all__ = ["InlineExecutor", "TaskError", "make_executor", "run_tasks"]

_INSTALL_HINT = 'pip install "gptrack-ctrl[sweep]"'


class TaskError(RuntimeError):
    """A task of :func:`run_tasks` raised; the original exception is the ``__cause__``.

    Attributes
    ----------
    index : int
        Position of the task in the task list.
    task : dict
        Its keyword arguments.
    """

    def __init__(self, index: int, task: Mapping[str, Any], error: BaseException) -> None:
        self.index, self.task, self.error = index, dict(task), error
        super().__init__(f"task {index} ({_format_task(task)}) failed: {type(error).__name__}: {error}")

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (self.index, self.task, self.error)


class InlineExecutor(cf.Executor):
    """A :class:`concurrent.futures.Executor` that runs every call in the calling thread, at ``submit``.

    The ``jobs=1`` executor of :func:`make_executor`: no processes to spawn, nothing to pickle, and
    tracebacks and debuggers work as in a plain loop.
    """

    def __init__(self) -> None:
        self._shutdown = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        """Run ``fn(*args, **kwargs)`` now; return a finished future holding its result or exception."""
        if self._shutdown:
            raise RuntimeError("cannot schedule new futures after shutdown")
        future: cf.Future = cf.Future()
        future.set_running_or_notify_cancel()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: B036 - handed to the future, re-raised by result()
            future.set_exception(exc)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Refuse further submissions (there is never anything running)."""
        self._shutdown = True


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError as exc:
        raise ImportError("running on a Dask scheduler needs dask.distributed: "
                          f'{_INSTALL_HINT}  (or pip install "distributed>=2024.1")') from exc
    return distributed


@contextlib.contextmanager
def make_executor(jobs: int = 2, scheduler: str | Any | None = None, *,
                  max_tasks_per_child: int | None = None) -> Iterator[cf.Executor]:
    """Context manager yielding a :class:`concurrent.futures.Executor` for :func:`run_tasks`.

    Parameters
    ----------
    jobs : int
        Local worker processes when ``scheduler`` is ``None``: ``jobs == 1`` runs the tasks in this process
        (:class:`InlineExecutor`); ``jobs > 1`` uses a :class:`~concurrent.futures.ProcessPoolExecutor` with the
        ``"spawn"`` start method (JAX is not fork-safe). Ignored with a scheduler (the cluster decides).
    scheduler : str, ``dask.distributed.Client`` or cluster object, optional
        A Dask scheduler address (``"tcp://host:8786"``), a client, or a cluster such as
        ``dask.distributed.LocalCluster``. The executor is ``client.get_executor(pure=False)`` (every task
        runs, even two with equal arguments). A client created here is closed on exit; a client passed in is
        left open. Needs ``dask.distributed``, imported only in this case.
    max_tasks_per_child : int, optional
        Replace a local worker process after this many tasks (Python >= 3.11; ignored before). Each fit
        compiles its own JAX functions, and a worker that has compiled a few dozen shapes can run out of
        memory for more; a fresh worker starts clean at the price of compiling again.

    Yields
    ------
    concurrent.futures.Executor
        Shut down on exit: waits for running tasks, and cancels the pending ones if the block raised.

    Raises
    ------
    ImportError
        If ``scheduler`` is given and ``dask.distributed`` is not installed.
    ValueError
        If ``jobs < 1``.
    """
    if scheduler is None:
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"jobs must be a positive int, got {jobs!r}")
        recycle = {"max_tasks_per_child": max_tasks_per_child} \
            if max_tasks_per_child is not None and sys.version_info >= (3, 11) else {}
        executor: cf.Executor = InlineExecutor() if jobs == 1 else cf.ProcessPoolExecutor(
            max_workers=jobs, mp_context=multiprocessing.get_context("spawn"), **recycle)
        client, own_client = None, False
    else:
        distributed = _import_distributed()
        own_client = not isinstance(scheduler, distributed.Client)
        client = distributed.Client(scheduler) if own_client else scheduler
        executor = client.get_executor(pure=False)
    failed = False
    try:
        yield executor
    except BaseException:
        failed = True
        raise
    finally:
        try:
            if failed and isinstance(executor, cf.ProcessPoolExecutor):
                executor.shutdown(wait=True, cancel_futures=True)
            else:
                executor.shutdown(wait=not failed)
        finally:
            if own_client and client is not None:
                client.close()


def _format_task(task: Mapping[str, Any], width: int = 300) -> str:
    text = ", ".join(f"{k}={v!r}" for k, v in task.items())
    return text if len(text) <= width else text[: width - 3] + "..."


def _call(fn: Callable[..., Any], task: Mapping[str, Any]) -> Any:
    # the task travels as one dict, so its keys can never collide with the executor's own submit() options
    return fn(**task)


def _as_completed(fn: Callable[..., Any], tasks: list[dict], executor: cf.Executor,
                  index: dict[cf.Future, int]) -> Iterator[tuple[int, cf.Future]]:
    """Submit the tasks and yield ``(task index, future)`` as they complete.

    Parameters
    ----------
    fn : callable
        The work unit.
    tasks : list of dict
        Its keyword arguments, one dict per call.
    executor : concurrent.futures.Executor
        Any executor but :class:`InlineExecutor`.
    index : dict
        Filled with ``future -> task index`` for every task submitted (the caller cancels them on error).

    Yields
    ------
    (int, concurrent.futures.Future)
        In completion order. A task that could not be submitted (a broken pool) comes as a failed future.

    Notes
    -----
    A process pool gets at most one task per worker at a time, and the next one only after a task has
    succeeded: a pool with ``max_tasks_per_child > 1`` and a backlog of queued tasks can stop replacing the
    workers that retire (seen on CPython 3.11) and then waits forever. Other executors, such as a Dask
    cluster's, get every task at once and schedule them themselves.
    """
    if not isinstance(executor, cf.ProcessPoolExecutor):
        for i, t in enumerate(tasks):
            index[executor.submit(_call, fn, t)] = i
        for future in cf.as_completed(index):
            yield index[future], future
        return
    queue = iter(enumerate(tasks))
    running: set[cf.Future] = set()

    def submit_next() -> None:
        item = next(queue, None)
        if item is None:
            return
        try:
            future = executor.submit(_call, fn, item[1])
        except cf.BrokenExecutor as exc:  # a worker died: report it as this task's failure
            future = cf.Future()
            future.set_exception(exc)
        index[future] = item[0]
        running.add(future)

    for _ in range(executor._max_workers):
        submit_next()
    while running:
        done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
        for future in done:
            running.remove(future)
            if not future.cancelled() and future.exception() is None:
                submit_next()
            yield index[future], future


def run_tasks(fn: Callable[..., Any], tasks: Sequence[Mapping[str, Any]], executor: cf.Executor, *,
              progress: bool = True, desc: str = "sweep",
              on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
    """Run ``fn(**task)`` for every task on ``executor``; return the results in task order.

    Parameters
    ----------
    fn : callable
        The work unit, called with each task's keyword arguments (picklable for process and Dask executors).
    tasks : sequence of dict
        Keyword arguments, one dict per call.
    executor : concurrent.futures.Executor
        From :func:`make_executor` (any executor works).
    progress : bool
        Show a tqdm bar that advances as tasks complete.
    desc : str
        Label of the bar.
    on_result : callable, optional
        Called as ``on_result(index, result)`` in this process as soon as each task completes (in completion
        order), e.g. to save intermediate results.

    Returns
    -------
    list
        ``[fn(**tasks[0]), fn(**tasks[1]), ...]``.

    Raises
    ------
    TaskError
        At the first task that raises (its index and keyword arguments in the message, the original exception
        as ``__cause__``); the tasks not yet started are cancelled.

    Examples
    --------
    >>> with make_executor(jobs=1) as ex:
    ...     run_tasks(round, [{"number": 2.567, "ndigits": 1}, {"number": -1.5}], ex, progress=False)
    [2.6, -2]
    """
    tasks = [dict(t) for t in tasks]
    results: list[Any] = [None] * len(tasks)
    index: dict[cf.Future, int] = {}
    if isinstance(executor, InlineExecutor):  # run one at a time, so the bar and on_result advance
        completed: Iterable[tuple[int, cf.Future]] = ((i, executor.submit(_call, fn, t)) for i, t in enumerate(tasks))
    else:
        completed = _as_completed(fn, tasks, executor, index)
    with tqdm(total=len(tasks), desc=desc, disable=not progress) as bar:
        try:
            for i, future in completed:
                try:
                    results[i] = future.result()
                except Exception as exc:
                    raise TaskError(i, tasks[i], exc) from exc
                if on_result is not None:
                    on_result(i, results[i])
                bar.update()
        except BaseException:
            for future in index:
                future.cancel()
            raise
    return results
