"""The daemon's tap: the frames it sends and receives, to tap clients and a rotating log.

How it works. The link calls the tap for every record (``Link.set_tap``: one hook
call, on the loop, per frame): :meth:`FrameTap.__call__` appends ``(seq, t, record,
rx)`` to a bounded deque and returns; a full deque drops its oldest frame, counted by
the writer from the gaps in ``seq`` (``dropped``): the loop never waits. Nothing else
happens on the loop. A writer
thread (:meth:`FrameTap._run`) wakes every :data:`FLUSH_S`, takes what queued and

- writes it to the log (``[tap] log = "frames.log"`` or ``.blf``, :class:`RotatingLog`):
  a new file every ``log_max_bytes`` (the full one renamed ``frames.000001.log`` ...),
  each one what python-can's ``LogReader`` opens (a ``.blf`` is complete once rotated
  or closed);
- sends it to every client of the tap socket (``[tap] socket``, default ``tap.sock``
  beside the API socket, the API socket's mode; ``fo monitor --daemon``) as candump
  ``-L`` lines, ``(unix time) fo ID#DATA R|T`` (CAN FD: ``ID##0DATA``), the format
  python-can's ``CanutilsLogReader`` reads. A client that falls more than
  :data:`CLIENT_BUFFER` bytes behind is dropped (counted), never waited for.

Times: the link's clock turned into Unix time by the offset measured when the tap
is attached (on a lockstep emulator, module time from that moment on). What it
costs: ``bench/tap.py`` (the hook per frame against the ``is None`` test of no tap,
the writer per frame), figures in docs/technician.md.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import os
import selectors
import socket
import threading
import time
from pathlib import Path
from typing import Any

from fo_firmware_host.errors import HostError
from protocol.bus_timing import fd_length
from protocol.ids import Record

log = logging.getLogger("fo.daemon.tap")

FLUSH_S = 0.02
"""How often the writer thread drains the queue."""
CLIENT_BUFFER = 4 << 20
"""Bytes a tap client may fall behind before it is dropped."""
MAX_CLIENTS = 8
LOG_SUFFIXES = (".log", ".blf")


class TapError(HostError):
    """The tap cannot start (log file or socket refused)."""


def candump_line(ts: float, can_id: int, data: bytes, rx: bool) -> str:
    """One frame as a candump ``-L`` line (channel ``fo``), as python-can writes it."""
    end = " R\n" if rx else " T\n"
    if len(data) > 8:
        data = data + bytes(fd_length(len(data)) - len(data))
        return f"({ts:.6f}) fo {can_id:03X}##0{data.hex().upper()}{end}"
    return f"({ts:.6f}) fo {can_id:03X}#{data.hex().upper()}{end}"


def parse_candump_line(line: str) -> tuple[float, Record, bool] | None:
    """A :func:`candump_line` back: (unix time, record, rx); None for any other line."""
    try:
        stamp, _channel, frame, direction = line.split()
        can_id, sep, data = frame.partition("#")
        if not sep or direction not in ("R", "T"):
            return None
        if data.startswith("#"):  # CAN FD: a flags nibble, then the data
            data = data[2:]
        return float(stamp.strip("()")), Record(int(can_id, 16), bytes.fromhex(data)), (
            direction == "R")
    except ValueError:
        return None


class RotatingLog:
    """The tap's log: ``frames.log`` (candump lines, written here: a tenth of python-can's
    cost per frame) or ``frames.blf`` (python-can's BLF writer); at ``max_bytes`` the file
    is closed and renamed ``frames.NNNNNN.log`` (numbered in order) and a new one begun."""

    def __init__(self, path: Path, max_bytes: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.max_bytes = max_bytes
        self.rotations = 0
        self._blf = path.suffix.lower() == ".blf"
        self._file: Any = None
        self._open()

    def _open(self) -> None:
        if self._blf:
            import can

            self._file = can.BLFWriter(str(self.path))
        else:
            self._file = self.path.open("w", encoding="ascii")

    def _size(self) -> int:
        if self._blf:
            return int(self._file.file_size())
        return int(self._file.tell())

    def write(self, frames: list[tuple[int, float, Record, bool]], offset: float) -> None:
        """Append ``frames`` ((seq, link time, record, rx)); rotate past ``max_bytes``."""
        if self._blf:
            import can

            put = self._file.on_message_received
            for _, t, r, rx in frames:
                data = r.data
                fd = len(data) > 8
                if fd:
                    data = data + bytes(fd_length(len(data)) - len(data))
                put(can.Message(timestamp=t + offset, arbitration_id=r.can_id, data=data,
                                is_extended_id=False, is_fd=fd, bitrate_switch=fd, is_rx=rx,
                                channel="fo"))
        else:
            self._file.write("".join(candump_line(t + offset, r.can_id, r.data, rx)
                                     for _, t, r, rx in frames))
            self._file.flush()
        if self._size() >= self.max_bytes:
            self.close()
            self.rotations += 1
            self.path.rename(self.path.with_name(
                f"{self.path.stem}.{self.rotations:06d}{self.path.suffix}"))
            self._open()

    def close(self) -> None:
        """Finish the current file (a .blf is complete only once closed)."""
        if self._file is not None:
            if self._blf:
                self._file.stop()
            else:
                self._file.close()
            self._file = None


class FrameTap:
    """The link hook, its bounded queue and the writer thread (see the module doc)."""

    def __init__(self, *, socket_path: Path | None = None, log_path: Path | None = None,
                 log_max_bytes: int = 50_000_000, queue_frames: int = 1 << 16,
                 socket_mode: int = 0o660) -> None:
        if log_path is not None and log_path.suffix.lower() not in LOG_SUFFIXES:
            raise TapError(f"tap.log: {log_path}: use a .log (candump) or .blf file")
        self.socket_path = socket_path
        self.log_path = log_path
        self.log_max_bytes = log_max_bytes
        self.socket_mode = socket_mode
        # the hook's whole work: one append (a full deque drops its oldest); the writer
        # counts the drops from the gaps in the sequence numbers
        self._queue: collections.deque[tuple[int, float, Record, bool]] = collections.deque(
            maxlen=queue_frames)
        self._append = self._queue.append
        self._seq = itertools.count()
        self._next_seq = 0
        self._offset = time.time()
        self.dropped = 0
        """Frames the full queue lost before the writer took them (it fell behind)."""
        self.clients_dropped = 0
        self.logged = 0
        self._clients: dict[socket.socket, bytearray] = {}
        self._server: socket.socket | None = None
        self._writer: RotatingLog | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fo-tap", daemon=True)

    # ------------------------------------------------------------ on the loop
    def attach(self, link: Any) -> None:
        """Observe ``link`` (a :class:`~fo_firmware_host.link.base.Link`) from now on."""
        self._offset = time.time() - link.now()
        link.set_tap(self)

    def __call__(self, t: float, record: Record, rx: bool) -> None:
        self._append((next(self._seq), t, record, rx))

    # ------------------------------------------------------------ start / stop
    def start(self) -> FrameTap:
        """Open the log and the socket, start the writer thread; TapError in one line."""
        if self.log_path is not None:
            try:
                self._writer = RotatingLog(self.log_path, self.log_max_bytes)
            except (OSError, ValueError) as exc:
                raise TapError(f"tap.log: {self.log_path}: cannot write: {exc}") from None
        if self.socket_path is not None:
            self._server = self._bind(self.socket_path)
        self._thread.start()
        return self

    def _bind(self, path: Path) -> socket.socket:
        from fo_firmware_host.daemon.server import check_socket_dir

        check_socket_dir(path.parent)
        with contextlib.suppress(FileNotFoundError):
            if path.is_socket():
                path.unlink()  # the daemon's own, from an earlier run (the API socket's
                # directory check and lock already refused a second daemon)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o777 & ~self.socket_mode)
        try:
            sock.bind(str(path))
            os.chmod(path, self.socket_mode)
        except OSError as exc:
            sock.close()
            raise TapError(f"tap.socket: {path}: cannot bind: {exc.strerror or exc}") from None
        finally:
            os.umask(old)
        sock.listen(MAX_CLIENTS)
        sock.setblocking(False)
        return sock

    def close(self) -> None:
        """Drain what is queued, close the log, the clients and the socket."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        for client in list(self._clients):
            client.close()
        self._clients.clear()
        if self._server is not None:
            self._server.close()
            self._server = None
            if self.socket_path is not None:
                with contextlib.suppress(OSError):
                    self.socket_path.unlink()

    def as_dict(self) -> dict[str, Any]:
        """For the daemon's status."""
        return {"frames": self.frames, "dropped": self.dropped, "logged": self.logged,
                "clients": len(self._clients), "clients_dropped": self.clients_dropped,
                "log": str(self.log_path) if self.log_path else None,
                "socket": str(self.socket_path) if self.socket_path else None}

    # ------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        if self._server is not None:
            sel.register(self._server, selectors.EVENT_READ)
        try:
            while True:
                stopping = self._stop.is_set()
                if self._server is not None:
                    for _key, _ in sel.select(FLUSH_S):
                        self._accept()
                else:
                    self._stop.wait(FLUSH_S)
                self._drain()
                if stopping:
                    return
        except Exception:  # the tap must never take the daemon down
            log.exception("tap writer stopped")
        finally:
            sel.close()

    def _accept(self) -> None:
        assert self._server is not None
        with contextlib.suppress(BlockingIOError):
            client, _ = self._server.accept()
            if len(self._clients) >= MAX_CLIENTS:
                client.close()
                return
            client.setblocking(False)
            self._clients[client] = bytearray()

    @property
    def frames(self) -> int:
        """Frames taken from the link (the writer's count: up to FLUSH_S behind)."""
        return self._next_seq

    def _drain(self) -> None:
        queue = self._queue
        n = len(queue)
        if not n:
            self._flush_clients()
            return
        frames = [queue.popleft() for _ in range(n)]
        self.dropped += frames[0][0] - self._next_seq
        self._next_seq = frames[-1][0] + 1
        offset = self._offset
        if self._writer is not None:
            self._writer.write(frames, offset)
            self.logged += n
        if self._clients:
            text = "".join(candump_line(t + offset, r.can_id, r.data, rx)
                           for _, t, r, rx in frames).encode()
            for buf in self._clients.values():
                buf += text
        self._flush_clients()

    def _flush_clients(self) -> None:
        for client, buf in list(self._clients.items()):
            try:
                if buf:
                    sent = client.send(buf)
                    del buf[:sent]
                elif client.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b"":
                    raise ConnectionResetError  # the client closed
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(client)
                continue
            if len(buf) > CLIENT_BUFFER:
                log.warning("tap client fell %d bytes behind; dropping it", len(buf))
                self.clients_dropped += 1
                self._drop(client)

    def _drop(self, client: socket.socket) -> None:
        self._clients.pop(client, None)
        client.close()


__all__ = ["CLIENT_BUFFER", "FLUSH_S", "FrameTap", "TapError", "candump_line",
           "parse_candump_line"]
