"""The daemon's worker processes: the live shape and the online re-solver.

How it works: the kinematics must not hold the loop's GIL, so each job runs
in a one-process pool of its own (:func:`start_pool`: ``spawn``, safe beside
the telemetry thread). Pools start before the loop does (spawning blocks)
and are warmed up once. Every worker dies with the daemon: its initializer
asks Linux for ``PR_SET_PDEATHSIG`` = SIGKILL (and exits at once if the
daemon is already gone), so a SIGKILL of the daemon leaves no process
behind; the multiprocessing resource tracker exits once its last writer is
gone. The loop never waits for a worker: :class:`LiveShape` submits a job
when one is due and takes the answer on a later cycle. The live shape's
worker (:class:`PipeWorker`) is a process on a pipe, with no thread in the
daemon: a process pool moves each job through two threads of its own (its
manager and its queue's feeder), which took the loop's GIL 25 times a second
at any phase of the cycle (a soak's kernel trace, docs/daemon.md "Where the
late ticks come from": up to the 200 us switch interval each time, 6 % of the
top 1 % host latencies); a pipe's job is pickled and its answer read by the
loop itself, after its commands went out. Workers run at
:data:`WORKER_NICE` (what any user may ask for): without real-time scheduling
the loop shares the CPUs with them by weight, and a live shape takes 10-30 ms
of CPU 25 times a second (a quarter to three quarters of a core), so at the
same nice level they would take the loop's share whenever the CPUs are busy.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ctypes
import logging
import multiprocessing
import os
import pickle
import select
import signal
import sys
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.daemon.live import SettleTracker, ShapeReport, measure, warm_up
from fo_firmware_host.daemon.player import Target

log = logging.getLogger("fo.daemon")

FloatArray = NDArray[np.float64]
_PR_SET_PDEATHSIG = 1
WORKER_NICE = 10
"""Niceness added to the worker processes (background work beside the loop)."""


def die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (nothing elsewhere).

    Safe as a ``preexec_fn`` and as a pool initializer: one system call.
    """
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)


def _init_worker(parent: int) -> None:
    die_with_parent()
    os.nice(WORKER_NICE)
    # A worker never spends minutes of CPU beside the loop building the compiled solver:
    # it uses the cache when present, else casadi's VM (docs/kinematics.md, "Instant start").
    os.environ["FO_NO_BUILD"] = "1"
    if os.getppid() != parent:  # the daemon died before the request took effect
        os._exit(0)


def start_pool() -> concurrent.futures.ProcessPoolExecutor:
    """A one-process pool whose worker dies with this process."""
    return concurrent.futures.ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
        initargs=(os.getpid(),))


async def started_pool() -> concurrent.futures.ProcessPoolExecutor:
    """:func:`start_pool`, with the kinematics loaded in the worker (awaited, at start-up)."""
    pool = start_pool()
    await asyncio.wrap_future(pool.submit(warm_up))
    return pool


def _resolve_online(seed: Any, shape: Any) -> Any:
    """Warm re-solve of ``shape`` from ``seed`` (runs in the worker process)."""
    from fo_firmware_host.kinematics import ik

    return ik.resolve(seed, shape.surface())


class PipeWorker:
    """One worker process on a pipe: :meth:`submit` a call, :meth:`result` takes its answer
    when there is one (never waits); no thread in this process (see the module's doc)."""

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, os.getpid()), daemon=True,
                                   name="fo-worker")
        self.process.start()
        child.close()
        # the answer's readiness, one system call (Connection.poll builds a selector each
        # time: ~20-40 us of Python, polled every cycle while a slow answer is due)
        self._ready = select.poll()
        self._ready.register(self._conn.fileno(), select.POLLIN)
        self.busy = False

    def submit(self, fn: Any, *args: Any) -> None:
        """Send ``fn(*args)`` to the worker (one call at a time)."""
        self._conn.send((fn, args))
        self.busy = True

    def result(self) -> tuple[bool, Any] | None:
        """(True, the value) or (False, the exception) of the call sent, or None while it
        runs. ``OSError`` / ``EOFError`` when the worker is gone."""
        if not self.busy or not self._ready.poll(0):
            return None
        self.busy = False
        answer: tuple[bool, Any] = self._conn.recv()
        return answer

    async def call(self, fn: Any, *args: Any, timeout: float = 120.0) -> Any:
        """``fn(*args)`` in the worker, awaited (start-up only: polls every 10 ms)."""
        self.submit(fn, *args)
        deadline = time.monotonic() + timeout
        while (answer := self.result()) is None:
            if time.monotonic() > deadline or not self.process.is_alive():
                raise RuntimeError("the worker process did not answer")
            await asyncio.sleep(0.01)
        ok, value = answer
        if not ok:
            raise value
        return value

    def close(self) -> None:
        """Stop the worker (it is killed with this process anyway)."""
        self._conn.close()
        self.process.kill()
        self.process.join(5.0)


def _serve(conn: Any, parent: int) -> None:
    """The worker's loop: calls in, answers out, until the pipe closes."""
    _init_worker(parent)
    while True:
        try:
            fn, args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            answer: tuple[bool, Any] = (True, fn(*args))
        except Exception as exc:
            answer = (False, _portable(exc))
        conn.send(answer)


def _portable(exc: Exception) -> Exception:
    """``exc`` if pickle rebuilds it, else a RuntimeError naming it (an exception with its
    own ``__init__`` is rebuilt from its ``args``, which may not fit: unpickling the answer
    would raise a TypeError in the daemon's loop)."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")
    return exc


class LiveShape:
    """The measured pose every ``1/shape_hz`` s of loop time, and the settle time of a goto."""

    def __init__(self, shape_hz: float) -> None:
        self.shape_hz = shape_hz
        self.worker: PipeWorker | None = None
        self.report: ShapeReport | None = None
        """The newest measurement."""
        self.settle = SettleTracker()
        self._target: Target | None = None
        self._serial = 0
        self._due = 0.0
        self._warm: FloatArray | None = None

    async def start(self) -> None:
        if self.shape_hz > 0:
            self.worker = PipeWorker()
            await self.worker.call(warm_up)

    def step(self, t: float, measured: FloatArray, target: Target | None, serial: int) -> None:
        """Take a finished measurement; submit the next one when due (never waits; looks
        for the answer from when the next is due on, one poll a cycle until it came)."""
        worker = self.worker
        if worker is None or t < self._due:
            return
        if worker.busy:
            try:
                answer = worker.result()
            except (OSError, EOFError) as exc:
                self._gone(exc)
                return
            if answer is None:
                return
            ok, value = answer
            if not ok:
                log.warning("live shape failed: %s", value)
            else:
                self.report = value
                self._warm = value.q if value.ok else None
                self.settle.update(value, self._serial)
        self._due = t + 1.0 / self.shape_hz
        if target is not self._target:
            self._target = target
            self._warm = None
        self._serial = serial
        try:
            worker.submit(measure, t, measured.copy(), target, self._warm)
        except OSError as exc:  # gone since its last answer (a broken pipe)
            self._gone(exc)

    def _gone(self, exc: BaseException) -> None:
        log.warning("live shape worker gone: %s", exc)
        self.close()

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None


class Resolver:
    """Online warm re-solves of interpolated surface targets (seconds when IPOPT runs)."""

    def __init__(self) -> None:
        self.pool: concurrent.futures.Executor | None = None
        self._future: concurrent.futures.Future[Any] | None = None
        self._for: tuple[int, Target] | None = None

    async def start(self) -> None:
        self.pool = await started_pool()

    def submit(self, serial: int, target: Target) -> None:
        """Re-solve ``target`` of motion ``serial`` (one at a time; others are skipped)."""
        if (self.pool is None or target.seed is None or target.shape is None
                or self._future is not None):
            return
        self._future = self.pool.submit(_resolve_online, target.seed, target.shape)
        self._for = (serial, target)

    def poll(self) -> tuple[int, Target, Any] | None:
        """(serial, target, solution) once a re-solve is done; None before (or if it failed)."""
        fut, job = self._future, self._for
        if fut is None or not fut.done() or job is None:
            return None
        self._future = self._for = None
        try:
            return (*job, fut.result())
        except Exception as exc:  # a failed re-solve keeps the interpolated target
            log.info("online re-solve of %s failed: %s", job[1].label, exc)
            return None

    def pids(self) -> list[int]:
        """The pool's worker processes (none before :meth:`start`)."""
        procs = getattr(self.pool, "_processes", None) or {}  # ProcessPoolExecutor's own
        return [int(pid) for pid in procs]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None


__all__ = ["WORKER_NICE", "LiveShape", "PipeWorker", "Resolver", "die_with_parent",
           "start_pool", "started_pool"]
