"""The controller in a solver process of its own: answers from another process with its
state kept, a controller's error and a dead worker reported to the cycle (which falls back)
and the worker replaced, a factory that fails reported at start, nothing left after close."""

from __future__ import annotations

import os
import signal

import pytest

from evdispatch.controller.realtime.solver_process import SolverProcess
from tests.support.controllers import Doubler, broken


@pytest.fixture
def worker():
    sp = SolverProcess(Doubler, cfg=None, start_timeout_s=60.0)
    try:
        yield sp
    finally:
        sp.close()


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_answers_come_from_one_worker_that_keeps_its_state(worker):
    assert worker.name == "doubler"
    answers = [worker.solve(x) for x in (1, 2.5, 10)]
    assert [a[1] for a in answers] == [2, 5.0, 20]
    assert [a[2] for a in answers] == [1, 2, 3]  # one controller, built once
    assert {a[0] for a in answers} == {worker.pid} and worker.pid != os.getpid()


def test_a_controller_error_is_raised_and_the_worker_stays(worker):
    pid = worker.pid
    with pytest.raises(RuntimeError, match="ValueError: negative input -1"):
        worker.solve(-1)
    assert worker.solve(3) == (pid, 6, 1)


def test_a_killed_worker_fails_one_solve_and_is_replaced(worker):
    old = worker.pid
    os.kill(old, signal.SIGKILL)
    with pytest.raises(RuntimeError, match="died"):
        worker.solve(1)
    assert _gone(old)  # reaped, not a zombie
    pid, y, calls = worker.solve(4)
    assert (y, calls) == (8, 1) and pid == worker.pid != old


def test_a_factory_that_fails_is_reported_at_start():
    with pytest.raises(RuntimeError, match="this site has no MPC"):
        SolverProcess(broken, cfg=None, start_timeout_s=60.0)


def test_close_leaves_no_process(worker):
    pid = worker.pid
    worker.solve(1)
    worker.close()
    assert _gone(pid) and worker.pid is None
    worker.close()  # twice is harmless
