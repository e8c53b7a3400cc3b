"""The daemon's worker processes: background work, below the loop's share of the CPUs."""

from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.daemon.workers import WORKER_NICE, LiveShape, PipeWorker, start_pool
from protocol.errors import FileFormatError


def test_workers_run_niced_below_the_loop() -> None:
    pool = start_pool()
    try:
        nice = pool.submit(os.nice, 0).result(timeout=60)
    finally:
        pool.shutdown()
    assert nice == min(os.nice(0) + WORKER_NICE, 19)


def _fail() -> None:
    raise ValueError("no pose")


async def test_pipe_worker_answers_niced_and_never_waits() -> None:
    worker = PipeWorker()
    try:
        assert await worker.call(os.nice, 0) == min(os.nice(0) + WORKER_NICE, 19)
        assert worker.result() is None  # nothing sent: no answer, no wait
        worker.submit(_fail)
        deadline = time.monotonic() + 60
        while (answer := worker.result()) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert answer is not None and not answer[0] and isinstance(answer[1], ValueError)
    finally:
        worker.close()
    assert not worker.process.is_alive()


def test_pipe_worker_adds_no_thread_to_the_daemon() -> None:
    before = threading.active_count()
    worker = PipeWorker()
    try:
        worker.submit(os.getpid)
        deadline = time.monotonic() + 60
        while worker.result() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert threading.active_count() == before  # a process pool adds two
    finally:
        worker.close()


def _fail_unpicklably() -> None:
    raise FileFormatError("table.json", "not a table")  # its args do not rebuild it


def _answer(worker: PipeWorker) -> tuple[bool, Any]:
    deadline = time.monotonic() + 60
    while (answer := worker.result()) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert answer is not None, "no answer in 60 s"
    return answer


def test_pipe_worker_answers_an_exception_pickle_cannot_rebuild() -> None:
    """An exception whose ``args`` do not rebuild it (a custom ``__init__``, as many of
    ours) comes back as a failure naming it, not as a TypeError out of ``result`` (which
    would end the daemon's cycle); the worker goes on."""
    worker = PipeWorker()
    try:
        worker.submit(_fail_unpicklably)
        ok, value = _answer(worker)
        assert not ok and "FileFormatError" in str(value) and "not a table" in str(value)
        worker.submit(os.getpid)
        assert _answer(worker) == (True, worker.process.pid)
    finally:
        worker.close()


def test_live_shape_gives_up_a_dead_worker_without_raising(
        caplog: pytest.LogCaptureFixture) -> None:
    """The worker gone before a job is sent (killed between two measurements): the live
    shape logs it and stops, the cycle goes on (no BrokenPipeError out of ``step``)."""
    live = LiveShape(25.0)
    live.worker = worker = PipeWorker()
    worker.process.kill()
    worker.process.join(30)
    live.step(1.0, np.zeros(24), None, 0)
    assert live.worker is None
    assert "live shape worker gone" in caplog.text
