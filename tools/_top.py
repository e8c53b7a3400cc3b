"""`fo monitor --top`: a live per-id table, like can.viewer and ``cantools monitor``.

How it works. :class:`TopModel` is pure: ``add(t, record)`` counts a frame
under its CAN id and keeps its last decoded value; ``rows(now)`` returns one
:class:`Row` per id, sorted by id. The rate of an id is its frames in the
sliding window ``(now - window_s, now]`` (1 s) over the window (over the time
since its first frame while that is shorter), so a silent id falls to 0 Hz. A message
with a cycle counter (``Sync.counter``, ``Feedback.sync``, ``Command.seq``)
also counts its gaps: a step other than +1 (mod 256) means frames were lost.
:func:`render` turns rows into fixed-width rich Text; the monitor shows it in a rich
``Live`` refreshed in place.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, TextIO

from protocol.ids import Record
from tools.monitor import Filter, Printer, describe, fields_text

#: message type -> its wrapping 8-bit cycle counter field.
COUNTER_FIELDS = {"Sync": "counter", "Feedback": "sync", "Command": "seq"}


@dataclass(frozen=True)
class Row:
    """One CAN id of the table."""

    can_id: int
    node: int
    name: str  # message type, or "??" if the last frame did not decode
    count: int
    rate_hz: float
    length: int  # data bytes of the last frame
    age_s: float  # since the last frame
    value: str  # the last decoded fields (or the decode error)
    errors: int  # frames that did not decode
    gaps: int  # cycle-counter steps other than +1

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"id": self.can_id, "node": self.node, "type": self.name, "count": self.count,
                "rate_hz": round(self.rate_hz, 1), "length": self.length,
                "age_s": round(self.age_s, 3), "value": self.value, "errors": self.errors,
                "gaps": self.gaps}


@dataclass
class _Entry:
    first_t: float
    times: deque[float]  # arrival times inside the window
    count: int = 0
    last_t: float = 0.0
    name: str = "??"
    length: int = 0
    value: str = ""
    errors: int = 0
    gaps: int = 0
    counter: int | None = None


class TopModel:
    """Frames in, one row per CAN id out (no I/O, no clock)."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._entries: dict[int, _Entry] = {}
        self.frames = 0

    def add(self, t: float, record: Record) -> str | None:
        """Count ``record``, seen at ``t`` seconds; its message type (None: undecodable)."""
        self.frames += 1
        e = self._entries.get(record.can_id)
        if e is None:
            e = self._entries[record.can_id] = _Entry(first_t=t, times=deque())
        e.times.append(t)
        self._trim(e, t)
        e.count += 1
        e.last_t = t
        e.length = len(record.data)
        described = describe(t, record)
        e.value = fields_text(described)
        if described["type"] is None:
            e.errors += 1
            e.name = "??"
            return None
        e.name = described["type"]
        counter_field = COUNTER_FIELDS.get(e.name)
        if counter_field is not None:
            counter = int(described[counter_field])
            if e.counter is not None and counter != (e.counter + 1) & 0xFF:
                e.gaps += 1
            e.counter = counter
        return e.name

    def _trim(self, e: _Entry, now: float) -> None:
        times, start = e.times, now - self.window_s
        while times and times[0] <= start:
            times.popleft()

    def rows(self, now: float) -> list[Row]:
        """The table at ``now`` (same clock as ``add``), sorted by CAN id."""
        out = []
        for can_id in sorted(self._entries):
            e = self._entries[can_id]
            self._trim(e, now)
            span = min(self.window_s, now - e.first_t)
            rate = len(e.times) / span if span > 0 else 0.0
            out.append(Row(can_id, can_id & 0x7F, e.name, e.count, rate, e.length,
                           max(0.0, now - e.last_t), e.value, e.errors, e.gaps))
        return out


#: the columns of the table: (header, width; negative = left-aligned).
COLUMNS = (("id", 6), ("node", 4), ("type", -16), ("count", 9), ("rate Hz", 8), ("len", 3),
           ("age s", 7), ("err", 5), ("gaps", 5), ("last value", -1))


def _line(cells: tuple[str, ...]) -> str:
    return " ".join(cell.ljust(-w) if w < 0 else cell.rjust(w)
                    for cell, (_, w) in zip(cells, COLUMNS, strict=True)).rstrip()


def render(rows: list[Row], *, title: str = "") -> Any:
    """``rows`` as a rich Text table of fixed-width lines (a rich Table costs ~1 ms a row)."""
    from rich.text import Text

    text = Text(no_wrap=True, overflow="ellipsis")
    if title:
        text.append(title + "\n", style="bold")
    text.append(_line(tuple(name for name, _ in COLUMNS)) + "\n", style="bold reverse")
    for r in rows:
        style = "red" if r.errors or r.gaps else ""
        text.append(_line((f"0x{r.can_id:03X}", str(r.node), r.name, str(r.count),
                           f"{r.rate_hz:.1f}", str(r.length), f"{r.age_s:.2f}", str(r.errors),
                           str(r.gaps), r.value)) + "\n", style=style)
    text.rstrip()
    return text


class LiveTop(Printer):
    """The monitor's sink for ``--top``: frames into a :class:`TopModel`, a rich Live table.

    Use as a context manager around the monitor. ``idle(now)`` (the monitor
    calls it after every receive) takes a snapshot of the rows at most every
    ``refresh_s`` seconds; rich's refresh thread draws the latest snapshot, so
    a slow terminal never holds up the link's reader.
    """

    def __init__(self, out: TextIO, *, keep: Filter, title: str = "",
                 refresh_s: float = 0.25) -> None:
        super().__init__(out, as_json=False, keep=keep)
        self.model = TopModel()
        self.title = title
        self.refresh_s = refresh_s
        self.now = 0.0
        self._taken = float("-inf")
        self._rows: list[Row] = []  # the snapshot drawn (replaced whole, never mutated)
        self._live: Any = None

    def __call__(self, t: float, record: Record) -> None:
        if not self.keep(record):
            return
        name = self.model.add(t, record)
        self.counts[name or "undecodable"] += 1
        self.shown += 1
        self.now = max(self.now, t)

    def idle(self, now: float) -> None:
        self.now = max(self.now, now)
        if now - self._taken >= self.refresh_s:
            self._taken = now
            self._rows = self.model.rows(self.now)

    def table(self) -> Any:
        """The table of the latest snapshot."""
        return render(self._rows, title=self.title)

    def __enter__(self) -> LiveTop:
        from rich.console import Console
        from rich.live import Live

        width = None if self.out.isatty() else 160  # a file or pipe: room for the values
        self._live = Live(console=Console(file=self.out, width=width), get_renderable=self.table,
                          refresh_per_second=1 / self.refresh_s)
        self._live.start()
        return self

    def __exit__(self, *exc: object) -> None:
        live, self._live = self._live, None
        if live is not None:
            self._rows = self.model.rows(self.now)
            live.stop()  # draws the last snapshot once more
            if not self.out.isatty():
                self.out.write("\n")
