"""Steering a running emulator: the control commands, their socket and a small client.

How it works. A line protocol over a Unix socket (``fo emulate --control PATH``):
each request is one line of text, ``COMMAND [ARGUMENTS]``, and each answer one
line of JSON, ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A line
that holds a ``=`` and no command word is a fault spec (``drop=0.01``), so the
grammar of ``--faults`` works as it is. The full list is in docs/emulator.md.

* :class:`Control` is the pure core: ``handle(line) -> dict``. Commands live in
  one table (``Control.commands``, name -> handler); a new command is one handler
  added with :meth:`Control.register` (``finger``, the virtual fingertip, is one:
  :func:`parse_finger` is its grammar, ``Control.finger`` the finger it steers).
  It runs in the server's event loop, so it may touch the module freely; work that
  takes longer than a SYNC period is sliced (:meth:`Control.prepare`).
* :func:`serve_control` is the asyncio edge (``asyncio.start_unix_server``):
  lines in, answers out, bounded line length, the socket file removed at the end.
* :class:`ControlClient` is the blocking client (``fo emulate-ctl``, tests):
  ``request(line) -> dict``, every wait bounded by its timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import os
import socket
import stat
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_mock.faults import FaultInjector
from hil_mock.fingertip import DEFAULT_SPEED, Fingertip, check_press, check_speed
from hil_mock.module import MotorModule
from protocol.errors import FOError

#: what an exhausted slice iterator gives :func:`serve_control`
_DONE = object()
#: longest request line accepted (bytes).
MAX_LINE = 64 * 1024

Handler = Callable[["Control", str], dict[str, Any]]


class ControlError(FOError):
    """A control request that cannot be carried out (bad command, no emulator there)."""


def _finite(values: Any) -> list[float | None]:
    """Floats for JSON: non-finite values become null (strict JSON has no NaN)."""
    return [float(v) if math.isfinite(v) else None for v in values]


class Control:
    """The control commands of one emulated module: ``handle(line) -> answer``."""

    def __init__(self, module: MotorModule, injector: FaultInjector | None = None) -> None:
        self.module = module
        self.injector = injector or FaultInjector(module)
        self.commands: dict[str, tuple[Handler, str]] = {}
        self.register("fault", _fault, "fault SPEC: inject faults now (the --faults grammar; "
                      "board and plant faults without @T start at once)")
        self.register("clear", _clear, "clear: end every fault now")
        self.register("truth", _truth, "truth: the module's true state (plant, boards, faults)")
        self.register("params", _params, "params: the plant's ground-truth parameters")
        self.register("log", _log, "log [N]: the last N fault records (default 20)")
        self.register("finger", _finger, f"finger {FINGER_USAGE}: the virtual fingertip "
                      "(force on a node along its normal, or the sphere moved in mm)")
        self.register("help", _help, "help: the commands")
        self._finger: Fingertip | None = None

        #: record the fingertip's track (``fo emulate --truth FILE``)
        self.record_finger = False

    @property
    def finger(self) -> Fingertip:
        """The module's virtual fingertip (made and hooked into the physics on first use)."""
        if self._finger is None:
            self._finger = Fingertip.attach(self.module)
            self._finger.recording = self.record_finger
        return self._finger

    @property
    def used_finger(self) -> Fingertip | None:
        """The fingertip if a command has used it, else None."""
        return self._finger

    def register(self, name: str, handler: Handler, usage: str) -> None:
        """Add (or replace) command ``name``; ``handler(control, argument_text) -> dict``
        raises :class:`ControlError` (or ``FOError``, ``ValueError``) for a bad request."""
        self.commands[name] = (handler, usage)

    def handle(self, line: str) -> dict[str, Any]:
        """One request line -> its answer (never raises for a bad request)."""
        text = line.strip()
        if not text:
            return {"ok": False, "error": "empty request (try: help)"}
        word, _, rest = text.partition(" ")
        if word not in self.commands and "=" in word:
            word, rest = "fault", text
        entry = self.commands.get(word)
        if entry is None:
            return {"ok": False, "error": f"unknown command {word!r} (try: help)"}
        try:
            answer = entry[0](self, rest.strip())
        except (FOError, ValueError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, **answer}

    def prepare(self, line: str) -> Iterator[None]:
        """The work ``line`` needs before :meth:`handle`, in slices of about a
        millisecond (yields between them): a ``finger`` command that turns the finger
        on fits the mechanism first (:meth:`Fingertip.fit_steps`). The socket runs the
        module's SYNCs between the slices; a bad line prepares nothing."""
        word, _, rest = line.strip().partition(" ")
        if word != "finger":
            return
        try:
            command = parse_finger(rest.strip())
        except ControlError:
            return
        if command.action != "off" and self.finger.mode is None:
            yield from self.finger.fit_steps()


def _fault(control: Control, spec: str) -> dict[str, Any]:
    if not spec:
        raise ControlError("fault needs a spec, e.g. drop=0.01 or reset=3")
    faults = control.injector.inject(spec, now=True)
    return {"t": control.module.t, "injected": [f.text for f in faults]}


def _clear(control: Control, _: str) -> dict[str, Any]:
    control.injector.clear()
    return {"t": control.module.t}


#: the grammar of ``finger`` (docs/emulator.md)
FINGER_USAGE = ("off | press node=N force=F [hz=H] [ramp=S] | "
                "move x=X y=Y z=Z [speed=V]")
_FINGER_KEYS = {"press": ({"node", "force"}, {"hz", "ramp"}),
                "move": ({"x", "y", "z"}, {"speed"}), "off": (set(), set())}


@dataclass(frozen=True)
class FingerCommand:
    """One parsed ``finger`` request: ``action`` and its ``key=value`` numbers."""

    action: str
    values: dict[str, float]

    def apply(self, finger: Fingertip, now: float) -> None:
        """Carry the command out on ``finger`` at module time ``now``."""
        v = self.values
        if self.action == "off":
            finger.off(now)
        elif self.action == "press":
            finger.press(int(v["node"]), v["force"], v.get("hz", 0.0), v.get("ramp", 0.0), now)
        else:
            target = np.array([v["x"], v["y"], v["z"]]) * 1e-3
            finger.move(target, v.get("speed", DEFAULT_SPEED * 1e3) * 1e-3, now)


def parse_finger(text: str) -> FingerCommand:
    """``off`` / ``press ...`` / ``move ...`` -> a :class:`FingerCommand` (ControlError,
    one line, if bad)."""
    words = text.split()
    if not words or words[0] not in _FINGER_KEYS:
        raise ControlError(f"finger {text!r}: expected {FINGER_USAGE}")
    action, items = words[0], words[1:]
    need, optional = _FINGER_KEYS[action]
    values: dict[str, float] = {}
    for item in items:
        key, eq, raw = item.partition("=")
        if not eq or key not in need | optional:
            allowed = " ".join(sorted(need | optional)) or "nothing"
            raise ControlError(f"finger {action}: unknown item {item!r} (takes {allowed})")
        if key in values:
            raise ControlError(f"finger {action}: {key}= given twice")
        try:
            number = float(raw)
        except ValueError:
            raise ControlError(f"finger {action}: {key}={raw!r} is not a number") from None
        if not math.isfinite(number):
            raise ControlError(f"finger {action}: {key}={raw} is not finite")
        values[key] = number
    missing = sorted(need - values.keys())
    if missing:
        raise ControlError(f"finger {action}: missing {', '.join(k + '=' for k in missing)}")
    try:
        if action == "press":
            check_press(values["node"], values["force"], values.get("hz", 0.0),
                        values.get("ramp", 0.0))
        elif action == "move":
            check_speed(values.get("speed", 1.0))
    except ValueError as exc:
        raise ControlError(f"finger {action}: {exc}") from None
    return FingerCommand(action, values)


def _finger(control: Control, arg: str) -> dict[str, Any]:
    command = parse_finger(arg)
    command.apply(control.finger, control.module.t)
    return {"t": control.module.t, "finger": control.finger.truth()}


def _truth(control: Control, _: str) -> dict[str, Any]:
    module = control.module
    plant = module.plant
    finger = control.used_finger
    return {
        "finger": finger.truth() if finger is not None else Fingertip.idle_truth(),
        "t": module.t,
        "joint_angle_rad": _finite(plant.joint_angle),
        "joint_velocity_rad_s": _finite(plant.joint_velocity),
        "motor_angle_rad": _finite(plant.motor_angle),
        "current_A": _finite(plant.current),
        "net_tension_N": _finite(plant.net_tension()),
        "boards": [{"node": b.node, "state": b.state.name, "powered": b.powered,
                    "fault_word": b.fault_word} for b in module.boards],
        "faults": dict(control.injector.counts),
        "stats": vars(module.stats),
    }


def _params(control: Control, _: str) -> dict[str, Any]:
    from hil_mock.truth import truth_json

    return {"truth": truth_json(control.module.params)}


def _log(control: Control, arg: str) -> dict[str, Any]:
    try:
        n = int(arg) if arg else 20
    except ValueError:
        raise ControlError(f"log takes a count, not {arg!r}") from None
    if n < 0:
        raise ControlError(f"log count {n} is negative")
    log = control.injector.log_json()
    return {"log": log[-n:] if n else []}


def _help(control: Control, _: str) -> dict[str, Any]:
    return {"commands": {name: usage for name, (_, usage) in control.commands.items()}}


# ---------------------------------------------------------------- socket edge


def _claim_socket_path(path: Path) -> None:
    """Remove a stale socket at ``path`` (no one answers); refuse anything else there."""
    try:
        mode = path.lstat().st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(mode):
        raise ControlError(f"control socket {path}: exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(str(path))
    except OSError:
        path.unlink(missing_ok=True)  # stale: nobody listens
        return
    finally:
        probe.close()
    raise ControlError(f"control socket {path}: another emulator is listening there")


async def _in_loop(fn: Callable[[], Any]) -> Any:
    await asyncio.sleep(0)  # what is due on the loop (the module's SYNCs) runs first
    return fn()


async def serve_control(path: str | Path, control: Control, *,
                        call: Callable[[Callable[[], Any]], Awaitable[Any]] = _in_loop
                        ) -> asyncio.AbstractServer:
    """Listen on the Unix socket ``path``; each line gets ``control.handle``'s answer.

    ``call(fn)`` runs each piece of work that touches the module where the module runs,
    between two of its wake-ups (the server's real-time driver: ``RealTimeDriver.call``;
    by default in this event loop). Close the returned server and call
    :func:`remove_socket` when done.
    """
    target = Path(path)
    _claim_socket_path(target)

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):  # over MAX_LINE
                    answer: dict[str, Any] = {"ok": False,
                                              "error": f"request over {MAX_LINE} bytes"}
                    writer.write(json.dumps(answer).encode() + b"\n")
                    break
                if not line:
                    break
                try:
                    text = line.decode("utf-8")
                except UnicodeDecodeError:
                    answer = {"ok": False, "error": "request is not UTF-8 text"}
                else:
                    slices = control.prepare(text)
                    step = functools.partial(next, slices, _DONE)
                    while await call(step) is not _DONE:
                        pass  # the SYNCs due run in between
                    answer = await call(functools.partial(control.handle, text))
                writer.write(json.dumps(answer, allow_nan=False).encode() + b"\n")
                await writer.drain()
        except (ConnectionError, BrokenPipeError):
            pass
        except asyncio.CancelledError:
            # the emulator stops with this client connected: end quietly (Python 3.11's
            # stream callback logs a cancelled handler as an "Exception in callback")
            pass
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, BrokenPipeError):
                await writer.wait_closed()

    try:
        server = await asyncio.start_unix_server(client, path=str(target), limit=MAX_LINE)
    except OSError as exc:
        raise ControlError(f"control socket {target}: {exc.strerror or exc}") from None
    os.chmod(target, 0o600)
    return server


def remove_socket(path: str | Path) -> None:
    """Remove the control socket file (idempotent)."""
    with contextlib.suppress(OSError):
        if stat.S_ISSOCK(Path(path).lstat().st_mode):
            Path(path).unlink()


# ---------------------------------------------------------------- client


class ControlClient:
    """A blocking client of a running emulator's control socket."""

    def __init__(self, path: str | Path, timeout: float = 5.0) -> None:
        self.path = str(path)
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._buffer = b""

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _connect(self) -> socket.socket:
        if self._sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout)
            try:
                sock.connect(self.path)
            except OSError as exc:
                sock.close()
                raise ControlError(f"control socket {self.path}: {exc.strerror or exc}"
                                   ) from None
            self._sock = sock
        return self._sock

    def request(self, line: str) -> dict[str, Any]:
        """Send one request line, return its answer (ControlError on a dead socket)."""
        if "\n" in line:
            raise ControlError("a request is one line")
        sock = self._connect()
        try:
            sock.sendall(line.encode("utf-8") + b"\n")
            while b"\n" not in self._buffer:
                chunk = sock.recv(65536)
                if not chunk:
                    raise ControlError(f"control socket {self.path}: closed by the emulator")
                self._buffer += chunk
        except TimeoutError:
            self.close()
            raise ControlError(f"control socket {self.path}: no answer in {self.timeout:g} s"
                               ) from None
        except OSError as exc:
            self.close()
            raise ControlError(f"control socket {self.path}: {exc.strerror or exc}") from None
        answer, _, self._buffer = self._buffer.partition(b"\n")
        result: dict[str, Any] = json.loads(answer)
        return result

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
