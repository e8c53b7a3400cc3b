"""A blocking client of the daemon's local API (what `fo ctl` and lab scripts use).

    with ApiClient() as fo:                      # default socket path
        fo.request("enable")
        fo.request("goto-shape", shape="bowl", duration_s=2.0)
        fo.request("subscribe", rate_hz=10)
        for event in fo.events(timeout=1.0):     # telemetry notifications, until timeout
            print(event["params"]["data"]["state"])

Every wait is bounded by ``timeout``. An error reply raises
:class:`~fo_firmware_host.daemon.api.ApiError` with its code; a daemon that
cannot be reached raises :class:`ClientError` (one line).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fo_firmware_host.daemon.api import ApiError, error_code_of, rpc_request
from fo_firmware_host.daemon.paths import default_socket_path
from fo_firmware_host.errors import HostError


class ClientError(HostError):
    """The daemon could not be reached, or the connection broke."""


class ApiClient:
    """One connection to the daemon (Unix socket, or loopback TCP with a token)."""

    def __init__(self, socket_path: str | os.PathLike[str] | None = None, *,
                 tcp: tuple[str, int] | None = None, token: str | None = None,
                 timeout: float = 5.0, max_events: int = 1000) -> None:
        self.socket_path = Path(socket_path) if socket_path is not None else None
        self.tcp = tcp
        self.token = token
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._next_id = 1
        self.pending_events: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=max_events
        )
        """Events received while waiting for a reply (oldest dropped beyond ``max_events``)."""

    @property
    def where(self) -> str:
        if self.tcp is not None:
            return f"tcp {self.tcp[0]}:{self.tcp[1]}"
        return str(self.socket_path or default_socket_path())

    def connect(self) -> ApiClient:
        """Open the connection (and authenticate on TCP)."""
        if self._sock is not None:
            return self
        try:
            if self.tcp is not None:
                sock = socket.create_connection(self.tcp, timeout=self.timeout)
            else:
                path = self.socket_path or default_socket_path()
                self.socket_path = path
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(self.timeout)
                try:
                    sock.connect(str(path))
                except OSError:
                    sock.close()
                    raise
        except OSError as exc:
            raise ClientError(f"cannot connect to {self.where}: {exc.strerror or exc} "
                              "(is `fo daemon` running?)") from None
        self._sock = sock
        if self.tcp is not None:
            self.request("auth", token=self.token or "")
        return self

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def __enter__(self) -> ApiClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, obj: dict[str, Any]) -> None:
        """Send one raw request object (no id added)."""
        sock = self.connect()._sock
        assert sock is not None
        try:
            sock.sendall(json.dumps(obj, allow_nan=False).encode() + b"\n")
        except OSError as exc:
            raise ClientError(f"{self.where}: send failed: {exc.strerror or exc}") from None

    def _line(self, deadline: float) -> dict[str, Any] | None:
        """The next message, or None at the deadline."""
        sock = self._sock
        assert sock is not None
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            sock.settimeout(left)
            try:
                data = sock.recv(65536)
            except TimeoutError:
                return None
            except OSError as exc:
                raise ClientError(f"{self.where}: {exc.strerror or exc}") from None
            if not data:
                raise ClientError(f"{self.where}: the daemon closed the connection")
            self._buf += data
        line, _, rest = bytes(self._buf).partition(b"\n")
        self._buf = bytearray(rest)
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            raise ClientError(f"{self.where}: sent a line that is not JSON") from None
        if not isinstance(obj, dict):
            raise ClientError(f"{self.where}: sent a message that is not a JSON object")
        return obj

    def reply(self, request_id: Any, timeout: float | None = None) -> dict[str, Any]:
        """Wait (bounded) for the reply to ``request_id``; queue events seen meanwhile."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self._line(deadline)
            if msg is None:
                raise ClientError(f"{self.where}: no reply within {self.timeout:g} s")
            if "id" not in msg:
                self.pending_events.append(msg)
                continue
            if msg.get("id") == request_id or msg.get("id") is None:
                return msg

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one JSON-RPC request and return its whole reply (``result`` or ``error``)."""
        rid = self._next_id
        self._next_id += 1
        self.send(rpc_request(method, {k: v for k, v in params.items() if v is not None}, rid))
        return self.reply(rid)

    def notify(self, method: str, **params: Any) -> None:
        """Send one JSON-RPC notification (served, never answered unless refused)."""
        self.send(rpc_request(method, {k: v for k, v in params.items() if v is not None}))

    def request(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one request and return its ``result``; :class:`ApiError` on an error reply."""
        msg = self.call(method, **params)
        code = error_code_of(msg)
        if code is None:
            result = msg.get("result", {})
            return result if isinstance(result, dict) else {"result": result}
        err = msg.get("error")
        message = err.get("message", "error") if isinstance(err, dict) else "error"
        raise ApiError(code, str(message), msg.get("id"))

    def events(self, timeout: float = 1.0) -> Iterator[dict[str, Any]]:
        """Yield events (notifications) until none arrives for ``timeout`` seconds."""
        while True:
            if self.pending_events:
                yield self.pending_events.popleft()
                continue
            msg = self._line(time.monotonic() + timeout)
            if msg is None:
                return
            if "id" not in msg:
                yield msg


__all__ = ["ApiClient", "ClientError"]
