"""The local API server: asyncio glue around :mod:`fo_firmware_host.daemon.api`.

How it works: each client connection gets a reader (one JSON-RPC message at
a time: parse -> checks -> :meth:`DaemonHandler.handle` -> one reply, none for
a notification) and a writer draining a bounded per-client queue. The reader
and writer are the transport's (JSON lines here, WebSocket frames in
:mod:`.web`); :meth:`ApiServer.serve_message` and everything after it is
shared, so both transports get the same replies, codes and ownership rules.
Replies wait for room in the queue (a socket client that does not read stalls
only itself; a WebSocket client is dropped instead). The server itself answers
``auth``, ``subscribe`` and ``unsubscribe``, rate-limits ``stream-shapes``,
and refuses a motion request that would seize another client's running
motion (``busy``) unless it says ``takeover``.

E-stop cannot be locked out: beyond :data:`MAX_CLIENTS` the server still
accepts up to :data:`ESTOP_SLOTS` connections that may send one request
within :data:`ESTOP_SLOT_S`; an ``estop`` is served, anything else gets
``overloaded`` and the connection closes (so idle connections cannot hold
the reserved slots either).

Listeners: a Unix socket (mode from the config, 0660 by default, created
with a restrictive umask so it is never more open than that, optionally
given a group) in a directory that must belong to the daemon's user and be
closed to others (created 0700 when missing); and only when configured a
TCP listener on a loopback address, where the first request must be
``auth`` with the token.

Telemetry fan-out: subscribers are grouped by rate (:class:`Subscription`).
The loop calls :meth:`ApiServer.publish_soon` every cycle: a look at each
rate's next due time, nothing per subscriber. When a rate is due, the event is
built and JSON-encoded once, framed once per transport (a line, a WebSocket
text frame) and the same bytes are written straight to every subscriber's
transport (no queue, no task per client), :data:`FANOUT_CHUNK` subscribers
per event-loop turn; this starts two turns later, i.e. once the loop task has
sent its next commands and waits for the feedback. Events never wait: a
subscriber whose transport holds more than :data:`SEND_BUFFER_LIMIT` unsent
bytes misses the event (counted; a gap in the rate's ``seq`` shows it), and a
client marked ``drop_when_full`` (the WebSocket) is dropped instead of
buffered.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import hmac
import json
import logging
import math
import os
import socket
import stat
import struct
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Protocol

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import AnyRequest, ApiError, ErrorCode
from fo_firmware_host.daemon.config import ApiSettings, TcpListener
from fo_firmware_host.errors import HostError
from protocol.errors import FOError

log = logging.getLogger("fo.daemon.api")

MAX_CLIENTS: Final = 64
ESTOP_SLOTS: Final = 8
"""Connections accepted beyond MAX_CLIENTS for one e-stop each."""
ESTOP_SLOT_S: Final = 2.0
"""How long a reserved-slot connection may take to send its request."""
CLOSE_TIMEOUT_S: Final = 2.0
SEND_BUFFER_LIMIT: Final = 256 * 1024
"""Unsent bytes a client's transport may hold before it misses telemetry events (or is dropped)."""
FANOUT_CHUNK: Final = 32
"""Subscribers written to in one event-loop turn (the rest in the next turns)."""


class ApiServerError(HostError):
    """The API server cannot start (socket path taken, bad group, ...)."""


@dataclass(frozen=True)
class ClientInfo:
    """Who sent a request."""

    id: int
    transport: str
    """"unix" or "tcp"."""
    peer: str
    """``uid=1000 pid=4242`` (Unix, from SO_PEERCRED) or ``127.0.0.1:50312`` (TCP)."""


class DaemonHandler(Protocol):
    """What the daemon implements for the server.

    ``handle`` gets every request except auth/subscribe/unsubscribe, already
    validated (targets inside the joint limits, no NaN) and ownership-checked.
    It returns the reply's ``result`` object or raises :class:`ApiError`
    (any other :class:`FOError` becomes ``bad-state``, anything else
    ``internal``). It must not block the event loop: it records the intent
    and lets the control loop act on its next cycle. ``estop`` must take
    effect on the next command the loop sends (never behind a lock or a
    queue); motion requests are served one at a time (an asyncio lock), every
    other request concurrently.
    """

    async def handle(self, client: ClientInfo, request: AnyRequest) -> Mapping[str, Any]:
        """Serve one request; return the ``result`` object."""
        ...

    def motion_active(self) -> bool:
        """True while a goto/play/stream motion is running (ownership applies only then)."""
        ...

    def client_gone(self, client: ClientInfo) -> None:
        """``client`` disconnected (end its stream, if it had one)."""
        ...


def _event_json(data: Mapping[str, Any]) -> str:
    """An event's data as compact strict JSON: plain json first (an event is mostly lists of
    Python floats: half the time of the strict walk), the strict walk when it holds NaN or
    numpy values (json refuses both)."""
    try:
        return json.dumps(data, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError):
        return api.encode_text(data)


def line_frame(payload: bytes) -> bytes:
    """A message as the socket sends it: one JSON line."""
    return payload + b"\n"


Framer = Callable[[bytes], bytes]
"""A transport's framing of one encoded message (``line_frame``, a WebSocket text frame)."""


class EventSink(Protocol):
    """Where a client's telemetry events are written (an asyncio transport is one)."""

    def write(self, data: bytes) -> None: ...

    def is_closing(self) -> bool: ...

    def get_write_buffer_size(self) -> int: ...


class Connection:
    """One connection, whatever its transport: a bounded reply queue; events written directly."""

    def __init__(self, info: ClientInfo, queue_len: int, stream_hz: float, authed: bool,
                 *, transport: EventSink | None = None, frame: Framer = line_frame,
                 drop_when_full: Callable[[], None] | None = None) -> None:
        self.info = info
        self.queue: asyncio.Queue[str | None] = asyncio.Queue(queue_len)
        self.authed = authed
        self.limiter = api.RateLimiter(stream_hz, burst=max(2.0, stream_hz / 10.0))
        self.rate_hz: float | None = None
        """The telemetry subscription's rate (None: not subscribed)."""
        self.transport = transport
        """Where telemetry events are written (None: this client gets none)."""
        self.frame = frame
        self.drop_when_full = drop_when_full
        """Set for a client that must be dropped, not waited for, when it cannot keep up."""
        self.dropping = False

    def _full(self) -> None:
        if self.drop_when_full is not None and not self.dropping:
            log.warning("client %d (%s) stopped reading; dropping it", self.info.id,
                        self.info.peer)
            self.dropping = True
            self.drop_when_full()

    def offer(self, message: str) -> bool:
        """Queue a message without waiting; False if there is no room (then a client marked
        ``drop_when_full`` is dropped)."""
        try:
            self.queue.put_nowait(message)
        except asyncio.QueueFull:
            self._full()
            return False
        return True

    def send_event(self, framed: bytes) -> bool:
        """Write one framed event to the transport now, unless its buffer is over the limit."""
        transport = self.transport
        if transport is None or transport.is_closing() or self.dropping:
            return False
        if transport.get_write_buffer_size() > SEND_BUFFER_LIMIT:
            self._full()
            return False
        transport.write(framed)
        return True

    async def put(self, message: str) -> None:
        """Queue a reply: wait for room (a stalled client stalls only itself), or drop it."""
        if self.drop_when_full is not None:
            self.offer(message)
        else:
            await self.queue.put(message)


class Subscription:
    """The subscribers at one rate: one event per tick of the rate, the same bytes for all."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.next_due = 0.0
        self.seq = 0
        """Events published at this rate (a subscriber that sees a gap missed events)."""
        self.members: dict[int, Connection] = {}

    def due(self, now: float) -> bool:
        """True when this rate's next event is due at ``now``."""
        return now >= self.next_due

    def advance(self, now: float) -> int:
        """Count one event at ``now``; the next is due on the rate's own time grid."""
        # subscribers at one rate share the grid: one event is built for all of them
        self.next_due = (math.floor(now / self.period + 1e-6) + 1) * self.period
        self.seq += 1
        return self.seq


def _peer_unix(writer: asyncio.StreamWriter) -> str:
    sock = writer.get_extra_info("socket")
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        pid, uid, _gid = struct.unpack("3i", raw)
    except (OSError, AttributeError):
        return "unix"
    return f"uid={uid} pid={pid}"


def check_socket_dir(directory: Path) -> None:
    """Create ``directory`` 0700 if missing; refuse one not ours or writable by others."""
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = directory.stat()
    except OSError as exc:
        raise ApiServerError(f"{directory}: cannot create the socket directory: "
                          f"{exc.strerror or exc}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ApiServerError(f"{directory}: not a directory")
    if st.st_uid != os.geteuid():
        raise ApiServerError(f"{directory}: socket directory owned by uid {st.st_uid}, not by the "
                          f"daemon's user (uid {os.geteuid()}); refusing to bind there")
    if st.st_mode & stat.S_IWOTH:
        raise ApiServerError(f"{directory}: socket directory writable by others "
                          f"(mode 0o{stat.S_IMODE(st.st_mode):o}); refusing to bind there")


def _bind_unix(path: Path, mode: int, group: str) -> socket.socket:
    """A listening Unix socket at ``path`` that is never more open than ``mode``."""
    check_socket_dir(path.parent)
    try:
        st = path.lstat()
    except FileNotFoundError:
        pass
    else:
        if not stat.S_ISSOCK(st.st_mode):
            raise ApiServerError(f"{path}: exists and is not a socket; not replacing it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink()  # stale: nobody listens
        else:
            raise ApiServerError(f"{path}: another daemon is listening on it")
        finally:
            probe.close()
    gid = -1
    if group:
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            raise ApiServerError(f"api.group: no group named {group!r}") from None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o777 & ~mode)
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise ApiServerError(f"{path}: cannot bind: {exc.strerror or exc}") from None
    finally:
        os.umask(old)
    try:
        if gid != -1:
            os.chown(path, -1, gid)
        os.chmod(path, mode)
        sock.listen(MAX_CLIENTS)
    except OSError as exc:
        sock.close()
        path.unlink(missing_ok=True)
        raise ApiServerError(f"{path}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    return sock


class ApiServer:
    """The API listeners and their clients, dispatching to a :class:`DaemonHandler`."""

    def __init__(self, handler: DaemonHandler, settings: ApiSettings,
                 limits: api.RequestLimits, *, stream_hz: float = 100.0) -> None:
        self.handler = handler
        self.settings = settings
        self.limits = limits
        self.stream_hz = stream_hz
        self.ownership = api.MotionOwnership()
        self.clients: dict[int, Connection] = {}
        self.telemetry_dropped = 0
        """Telemetry events dropped over all clients (slow readers)."""
        self._rates: dict[float, Subscription] = {}
        self._next_due = math.inf
        """The earliest rate's next due time (inf: no subscriber)."""
        self._publish_pending = False
        self._servers: list[asyncio.AbstractServer] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._next_id = 1
        self._estop_slots = 0
        self._writers: dict[int, asyncio.StreamWriter] = {}
        """The socket clients' writers (closed by :meth:`close`)."""
        self._motion_lock = asyncio.Lock()
        self._socket_ino: int | None = None
        self.tokens: dict[str, str] = {"tcp": settings.tcp.token} if settings.tcp else {}
        """The token a transport's clients authenticate with (none: not needed there)."""
        self.tcp_port: int | None = None
        """The TCP port actually bound (when a listener is configured; port 0 picks one)."""

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Bind the listeners (Unix socket, and the loopback TCP listener if configured)."""
        s = self.settings
        sock = _bind_unix(s.socket, s.mode, s.group)
        self._socket_ino = os.stat(s.socket).st_ino
        self._servers.append(
            await asyncio.start_unix_server(self._on_unix, sock=sock, limit=api.MAX_LINE + 2)
        )
        log.info("API on %s (mode 0o%o)", s.socket, s.mode)
        if s.tcp is not None:
            await self._start_tcp(s.tcp)

    async def _start_tcp(self, tcp: TcpListener) -> None:
        try:
            server = await asyncio.start_server(self._on_tcp, host=tcp.host, port=tcp.port,
                                                limit=api.MAX_LINE + 2)
        except OSError as exc:
            raise ApiServerError(f"api.tcp {tcp.host}:{tcp.port}: {exc.strerror or exc}") from None
        self._servers.append(server)
        self.tcp_port = server.sockets[0].getsockname()[1]
        log.info("API also on tcp %s:%d (token required)", tcp.host, self.tcp_port)

    async def close(self) -> None:
        """Stop listening, say goodbye to every client, remove the socket file."""
        for server in self._servers:
            server.close()
        for client in list(self.clients.values()):
            with contextlib.suppress(asyncio.QueueFull):
                client.queue.put_nowait(None)
            if (writer := self._writers.get(client.info.id)) is not None:
                writer.close()
        tasks = list(self._tasks)
        if tasks:
            _done, pending = await asyncio.wait(tasks, timeout=CLOSE_TIMEOUT_S)
            for task in pending:
                task.cancel()
            if pending:
                await asyncio.wait(pending, timeout=CLOSE_TIMEOUT_S)
        for server in self._servers:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(server.wait_closed(), CLOSE_TIMEOUT_S)
        self._servers.clear()
        path = self.settings.socket
        with contextlib.suppress(OSError):
            if self._socket_ino is not None and os.stat(path).st_ino == self._socket_ino:
                path.unlink()
        self._socket_ino = None

    async def __aenter__(self) -> ApiServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ telemetry

    def publish_soon(self, now: float, build: Callable[[], Mapping[str, Any]]) -> bool:
        """The loop's call, once per cycle: if a rate is due at ``now``, :meth:`publish`
        after the loop task's next send (two event-loop turns on). True if scheduled.

        Costs a look at each subscription rate: nothing per subscriber.
        """
        if now < self._next_due or self._publish_pending:
            return False
        self._publish_pending = True
        # turn 1 is the cycle's own yield, before the next tick sends; turn 2 runs while the
        # loop task waits for the feedback of that send
        loop = asyncio.get_running_loop()
        loop.call_soon(loop.call_soon, self._publish_later, now, build)
        return True

    def _publish_later(self, now: float, build: Callable[[], Mapping[str, Any]]) -> None:
        self._publish_pending = False
        self.publish(now, build)

    def publish(self, now: float, build: Callable[[], Mapping[str, Any]]) -> int:
        """Write one telemetry event to the subscribers of every rate due at ``now``; return
        how many got it at once (beyond :data:`FANOUT_CHUNK` subscribers the rest follow in the
        next loop turns). ``build`` makes the event's ``data``: called once, only when a rate
        is due. Never blocks; call it from the event loop's thread.
        """
        due = [s for s in self._rates.values() if s.due(now)]
        if not due:
            return 0
        data = _event_json(build())
        writes: list[tuple[Connection, bytes]] = []
        for sub in due:
            seq = sub.advance(now)
            payload = (f'{{"jsonrpc":"2.0","method":"telemetry","params":{{"seq":{seq},'
                       f'"data":{data}}}}}').encode()
            framed: dict[Framer, bytes] = {}
            for c in sub.members.values():
                if (out := framed.get(c.frame)) is None:
                    out = framed[c.frame] = c.frame(payload)
                writes.append((c, out))
        self._update_due()
        return self._write_events(writes)

    def _write_events(self, writes: list[tuple[Connection, bytes]]) -> int:
        """Write the first :data:`FANOUT_CHUNK` events now, the rest in the next loop turns
        (the loop task is never held up by more than one chunk); return how many succeeded."""
        sent = 0
        for c, out in writes[:FANOUT_CHUNK]:
            if c.send_event(out):
                sent += 1
            else:
                self.telemetry_dropped += 1
        if len(writes) > FANOUT_CHUNK:
            asyncio.get_running_loop().call_soon(self._write_events, writes[FANOUT_CHUNK:])
        return sent

    def _update_due(self) -> None:
        self._next_due = min((s.next_due for s in self._rates.values()), default=math.inf)

    def notify(self, client_id: int, event: str, **fields: Any) -> bool:
        """Send one notification to a client without waiting (False if it could not be queued)."""
        client = self.clients.get(client_id)
        if client is None:
            return False
        return client.offer(api.encode_text(api.notification(event, **fields)))

    @property
    def subscribers(self) -> int:
        return sum(len(s.members) for s in self._rates.values())

    def subscribe(self, client: Connection, rate_hz: float | None) -> None:
        """Move ``client`` to the subscription at ``rate_hz`` (None: unsubscribe)."""
        old = client.rate_hz
        if old is not None and (sub := self._rates.get(old)) is not None:
            sub.members.pop(client.info.id, None)
            if not sub.members:
                del self._rates[old]
        client.rate_hz = rate_hz
        if rate_hz is not None:
            self._rates.setdefault(rate_hz, Subscription(rate_hz)).members[client.info.id] = client
        self._update_due()

    def stats(self) -> dict[str, Any]:
        """The server's own figures (merged into the status reply)."""
        return {
            "clients": len(self.clients),
            "subscribers": self.subscribers,
            "motion_owner": self.ownership.owner,
            "telemetry_events_dropped": self.telemetry_dropped,
        }

    # ------------------------------------------------------------------ clients

    async def _on_unix(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await self._serve(reader, writer, "unix", _peer_unix(writer), authed=True)

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        where = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        await self._serve(reader, writer, "tcp", where, authed=False)

    def new_client(self, transport: str, peer: str, *, authed: bool, queue_len: int | None = None,
                   events: EventSink | None = None, frame: Framer = line_frame,
                   drop_when_full: Callable[[], None] | None = None) -> Connection:
        """A client for a new connection (not yet counted: see :meth:`attach`); telemetry
        events go to ``events`` framed by ``frame``."""
        info = ClientInfo(self._next_id, transport, peer)
        self._next_id += 1
        return Connection(info, queue_len or self.settings.client_queue, self.stream_hz, authed,
                          transport=events, frame=frame, drop_when_full=drop_when_full)

    def full(self, transports: tuple[str, ...] = ("unix", "tcp"), limit: int = MAX_CLIENTS
             ) -> bool:
        """True when a new connection over ``transports`` gets only the reserved e-stop slot."""
        return sum(c.info.transport in transports for c in self.clients.values()) >= limit

    def attach(self, client: Connection) -> None:
        """Count ``client`` as connected (subscriptions, notifications, ownership)."""
        self.clients[client.info.id] = client
        log.info("client %d connected (%s %s)", client.info.id, client.info.transport,
                 client.info.peer)

    def detach(self, client: Connection) -> None:
        """``client`` is gone: release its motion, tell the handler, end its sender."""
        info = client.info
        self.clients.pop(info.id, None)
        self.subscribe(client, None)
        if self.ownership.release(info.id):
            log.info("client %d gone while owning the motion", info.id)
        try:
            self.handler.client_gone(info)
        except Exception:
            log.exception("client_gone(%d) failed", info.id)
        with contextlib.suppress(asyncio.QueueFull):
            client.queue.put_nowait(None)
        log.info("client %d disconnected", info.id)

    def track(self, task: asyncio.Task[Any]) -> None:
        """A connection task that :meth:`close` waits for."""
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                     transport: str, peer: str, *, authed: bool) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.track(task)
        client = self.new_client(transport, peer, authed=authed, events=writer.transport)
        if self.full():
            try:
                await self._estop_only(client, reader, writer)
            finally:
                writer.close()
            return
        self._writers[client.info.id] = writer
        self.attach(client)
        sender = asyncio.create_task(self._send(client, writer))
        try:
            await self._read(client, reader)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self.detach(client)
            self._writers.pop(client.info.id, None)
            try:
                await asyncio.wait_for(sender, CLOSE_TIMEOUT_S)
            except (TimeoutError, asyncio.CancelledError, OSError, ConnectionError):
                sender.cancel()
            writer.close()

    async def _estop_only(self, client: Connection, reader: asyncio.StreamReader,
                          writer: asyncio.StreamWriter) -> None:
        """A connection beyond the limit: one e-stop is served, anything else refused."""
        reply = await self.estop_slot(client, reader.readline)
        writer.write(api.encode_text(reply).encode() + b"\n")
        with contextlib.suppress(OSError, TimeoutError):
            await asyncio.wait_for(writer.drain(), CLOSE_TIMEOUT_S)

    async def estop_slot(self, client: Connection,
                         receive: Callable[[], Awaitable[bytes | str]]) -> Mapping[str, Any]:
        """The reply on a reserved slot: one e-stop (``receive``d within ESTOP_SLOT_S) is served."""
        info = client.info
        refusal = f"too many clients ({MAX_CLIENTS}); only estop is served"
        reply: Mapping[str, Any] = api.error_reply(None, ErrorCode.OVERLOADED, refusal)
        if self._estop_slots < ESTOP_SLOTS:
            self._estop_slots += 1
            try:
                message = await asyncio.wait_for(receive(), ESTOP_SLOT_S)
                request = api.parse_request(message, self.limits)
                if isinstance(request, api.Estop) and client.authed:
                    log.warning("client %d (%s): e-stop on a reserved slot", info.id, info.peer)
                    reply = api.ok_reply(request.id, await self.handler.handle(info, request))
                else:
                    reply = api.error_reply(request.id, ErrorCode.OVERLOADED, refusal)
            except (TimeoutError, ValueError, ConnectionError, asyncio.IncompleteReadError,
                    asyncio.LimitOverrunError, ApiError):
                pass
            finally:
                self._estop_slots -= 1
        log.warning("client %d (%s): %d clients already", info.id, info.peer, MAX_CLIENTS)
        return reply

    async def _send(self, client: Connection, writer: asyncio.StreamWriter) -> None:
        while True:
            message = await client.queue.get()
            if message is None:
                break
            writer.write(message.encode() + b"\n")
            try:
                await writer.drain()
            except (ConnectionError, OSError):
                break
        with contextlib.suppress(ConnectionError, OSError):
            if writer.can_write_eof():
                writer.write_eof()

    async def _reply(self, client: Connection, reply: Mapping[str, Any]) -> None:
        await client.put(api.encode_text(reply))

    async def _read(self, client: Connection, reader: asyncio.StreamReader) -> None:
        while True:
            try:
                line = await reader.readline()
            except (ValueError, asyncio.LimitOverrunError):
                await self._reply(client, api.error_reply(
                    None, ErrorCode.MALFORMED, f"line longer than {api.MAX_LINE} bytes; closing"))
                return
            if not line:
                return
            if not line.strip():
                continue
            keep_open = await self.serve_message(client, line)
            if not keep_open:
                return

    async def serve_message(self, client: Connection, message: bytes | str) -> bool:
        """Serve one request message (any transport); False to close the connection."""
        try:
            request = api.parse_request(message, self.limits)
        except ApiError as exc:
            await self._reply(client, exc.reply())
            return True
        if isinstance(request, api.Auth):
            return await self._auth(client, request)
        if not client.authed:
            await self._reply(client, api.error_reply(
                request.id, ErrorCode.UNAUTHORIZED, "send auth with the token first"))
            return True
        try:
            result = await self._dispatch(client, request)
        except ApiError as exc:
            await self._reply(client, api.error_reply(request.id, exc.code, exc.message))
        except FOError as exc:
            await self._reply(client, api.error_reply(request.id, ErrorCode.BAD_STATE, str(exc)))
        except Exception as exc:
            log.exception("request %r from client %d failed", request, client.info.id)
            await self._reply(client, api.error_reply(
                request.id, ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"))
        else:
            if request.wants_reply:
                await self._reply(client, api.ok_reply(request.id, result))
        return True

    async def _auth(self, client: Connection, request: api.Auth) -> bool:
        token = self.tokens.get(client.info.transport, "")
        if client.authed and not token:
            await self._reply(client, api.ok_reply(request.id, {"auth": "not needed here"}))
            return True
        if token and hmac.compare_digest(request.token.encode(), token.encode()):
            client.authed = True
            await self._reply(client, api.ok_reply(request.id, {"auth": "ok"}))
            return True
        log.warning("client %d (%s): wrong token", client.info.id, client.info.peer)
        await asyncio.sleep(0.2)  # slow down guessing
        await self._reply(client, api.error_reply(request.id, ErrorCode.UNAUTHORIZED,
                                                  "wrong token; closing"))
        return False

    async def _dispatch(self, client: Connection, request: AnyRequest) -> Mapping[str, Any]:
        cid = client.info.id
        if isinstance(request, api.Subscribe):
            self.subscribe(client, request.rate_hz)
            return {"subscribed": True, "rate_hz": request.rate_hz}
        if isinstance(request, api.Unsubscribe):
            was = client.rate_hz is not None
            self.subscribe(client, None)
            return {"subscribed": False, "was_subscribed": was}
        if isinstance(request, api.StreamShapes) and not client.limiter.allow(
            asyncio.get_running_loop().time()
        ):
            raise ApiError(ErrorCode.RATE_LIMITED,
                           f"stream-shapes faster than {self.stream_hz:g} Hz", request.id)
        if isinstance(request, api.MotionRequest):
            # check, serve and record ownership as one step (two clients cannot both claim)
            async with self._motion_lock:
                self.ownership.check(cid, request, self.handler.motion_active())
                result = dict(await self.handler.handle(client.info, request))
                previous = self.ownership.granted(cid, request)
            if previous is not None:
                log.info("client %d took over the motion from client %d", cid, previous)
                self.notify(previous, "motion-taken-over", by=cid)
            return result
        result = dict(await self.handler.handle(client.info, request))
        if isinstance(request, api.Status):
            result.setdefault("api", self.stats())
        return result


__all__ = ["ESTOP_SLOTS", "FANOUT_CHUNK", "MAX_CLIENTS", "SEND_BUFFER_LIMIT", "ApiServer",
           "ApiServerError", "ClientInfo", "Connection", "DaemonHandler", "EventSink", "Framer",
           "Subscription", "check_socket_dir", "line_frame"]
