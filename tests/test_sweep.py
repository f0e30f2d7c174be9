"""gptrack_ctrl.sweep: one code path for local processes and a Dask cluster."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map
from gptrack_ctrl.sweep import InlineExecutor, TaskError, make_executor, run_tasks

TASKS = [{"Hr": 1, "R": 1e-2}, {"Hr": 3, "R": 1e-1}]


def lq_gain(Hr: int, R: float) -> np.ndarray:
    """Module-level work unit (picklable): the LQ tracking gain of the cart-pole."""
    plant = CartPole()
    c = plant.tracking_output
    reference = LinearReference.first_order(0.98, 0.6, cart_position_map(plant.n))
    return design_lq_tracker(plant.linearize(), Hr, Q=np.outer(c, c), R=R, reference=reference, u_max=10.0).K


def worker_pid(k: int) -> int:
    """Module-level work unit: the id of the process that ran task ``k``."""
    return os.getpid()


def exit_if_one(k: int) -> int:
    """Module-level work unit whose task 1 kills its worker process."""
    if k == 1:
        os._exit(1)
    return k


def fail_if_negative(x: int) -> int:
    if x < 0:
        raise ValueError("negative input")
    return x


@pytest.fixture(scope="module")
def expected() -> list[np.ndarray]:
    return [lq_gain(**t) for t in TASKS]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        yield cluster


def _check(results: list[np.ndarray], expected: list[np.ndarray]) -> None:
    assert len(results) == len(expected)
    for got, want in zip(results, expected):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_dask_cluster_object(cluster, expected):
    with make_executor(scheduler=cluster) as ex:
        _check(run_tasks(lq_gain, TASKS, ex, progress=False), expected)


def test_dask_address_and_client(cluster, expected):
    distributed = pytest.importorskip("distributed")
    with make_executor(scheduler=cluster.scheduler_address) as ex:
        _check(run_tasks(lq_gain, TASKS[::-1], ex, progress=False), expected[::-1])
    with distributed.Client(cluster) as client:
        with make_executor(scheduler=client) as ex:
            assert run_tasks(fail_if_negative, [{"x": 1}], ex, progress=False) == [1]
        assert client.status == "running"  # a client passed in is left open


def test_local_processes(expected):
    seen = []
    with make_executor(jobs=2) as ex:
        results = run_tasks(lq_gain, TASKS, ex, progress=False, on_result=lambda i, r: seen.append(i))
    _check(results, expected)
    assert sorted(seen) == [0, 1]


@pytest.mark.skipif(sys.version_info < (3, 11), reason="max_tasks_per_child needs Python 3.11")
def test_local_workers_are_replaced_after_max_tasks_per_child():
    with make_executor(jobs=2, max_tasks_per_child=1) as ex:
        pids = run_tasks(worker_pid, [{"k": k} for k in range(3)], ex, progress=False)
    assert len(set(pids)) == 3 and os.getpid() not in pids


def test_inline(expected):
    with make_executor(jobs=1) as ex:
        assert isinstance(ex, InlineExecutor)
        _check(run_tasks(lq_gain, TASKS, ex, progress=False), expected)


@pytest.mark.parametrize("where", ["inline", "dask"])
def test_failing_task_names_its_arguments(where, request):
    kwargs = {"scheduler": request.getfixturevalue("cluster")} if where == "dask" else {"jobs": 1}
    tasks = [{"x": 1}, {"x": -7}, {"x": 2}]
    with pytest.raises(TaskError, match=r"task 1 \(x=-7\) failed: ValueError: negative input") as info:
        with make_executor(**kwargs) as ex:
            run_tasks(fail_if_negative, tasks, ex, progress=False)
    assert info.value.task == {"x": -7} and info.value.index == 1
    assert isinstance(info.value.__cause__, ValueError)


def test_missing_distributed_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # makes `import distributed` raise ImportError
    with pytest.raises(ImportError, match=r'pip install "gptrack-ctrl\[sweep\]"'):
        with make_executor(scheduler="tcp://127.0.0.1:1"):
            pass


def test_bad_jobs():
    with pytest.raises(ValueError, match="jobs"):
        with make_executor(jobs=0):
            pass


_LONG_SWEEP = """
import os
from gptrack_ctrl.sweep import make_executor, run_tasks
with make_executor(jobs=2, max_tasks_per_child=2) as ex:
    pids = run_tasks(os.getpid, [{}] * 9, ex, progress=False)
print(len(pids), len(set(pids)))
"""


@pytest.mark.skipif(sys.version_info < (3, 11), reason="max_tasks_per_child needs Python 3.11")
def test_retiring_workers_do_not_deadlock_a_long_sweep():
    # more tasks than jobs * max_tasks_per_child (> 1): with a queued backlog the pool can stop replacing the
    # workers that retire, and then waits forever (run in a subprocess, so that a hang is a timeout, not a hung
    # test session)
    try:
        out = subprocess.run([sys.executable, "-c", _LONG_SWEEP], capture_output=True, text=True, timeout=120,
                             check=True).stdout.split()
    except subprocess.TimeoutExpired:
        pytest.fail("the sweep hung after the first workers retired")
    assert int(out[0]) == 9 and int(out[1]) >= 5  # 9 tasks, at most 2 per worker


def test_a_worker_that_dies_is_a_task_error():
    with pytest.raises(TaskError, match="BrokenProcessPool|terminated abruptly"):
        with make_executor(jobs=2) as ex:
            run_tasks(exit_if_one, [{"k": k} for k in range(5)], ex, progress=False)
