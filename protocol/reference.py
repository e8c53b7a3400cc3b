"""The protocol reference page (``docs/protocol.md``), generated from the schema.

``fo protocol --docs docs/protocol.md`` rewrites it; a test fails when the
committed page differs from what this module generates.
"""

from __future__ import annotations

from protocol import as5040, bus_timing, codec, framing, lifecycle, schema
from protocol.ids import Record
from protocol.schema import CLASSIC_AXES


def _fields(cls: type[schema.Message]) -> str:
    parts = []
    layout = codec.LAYOUTS[cls]
    for name, w in schema.wire_fields(cls):
        text = f"`{name}` {w.kind}"
        if w.per_axis:
            text += "[axes]"
        if w.scale != 1.0:
            text += f" x{w.scale:g}"
        if w.unit:
            text += f" {w.unit}"
        parts.append(text)
        if not w.per_axis and layout.variable_axes and name == layout.scalars[-1][0]:
            parts.append("`n_axes` u8")
    return ", ".join(parts) if parts else "-"


def _size(cls: type[schema.Message]) -> str:
    layout = codec.LAYOUTS[cls]
    if layout.variable_axes:
        return f"{layout.head.size} + {layout.axis_bytes}/axis ({layout.size(CLASSIC_AXES)} for 4)"
    return str(layout.size(CLASSIC_AXES if layout.axes_fields else 0))


def budget_rows(boards: int = 6) -> list[tuple[str, int, float, float]]:
    """(link, frames per cycle, bus time per cycle s, cycle limit Hz at 100 %) for the module."""
    sizes = {cls: codec.LAYOUTS[cls].size(CLASSIC_AXES) for cls in schema.MESSAGES}
    sync = sizes[schema.Sync]
    slow_div = int(schema.PARAMETERS_BY_NAME["slow_divider"].default)
    classic_fast = [sync] + [sizes[schema.FeedbackAngles], sizes[schema.FeedbackMotor]] * boards \
        + [sizes[schema.CommandSetpoints]] * boards
    t_fast = sum(bus_timing.classic_time_s(n) for n in classic_fast)
    t_slow = boards * bus_timing.classic_time_s(sizes[schema.FeedbackCurrent]) / slow_div
    full = [sync] + [sizes[schema.Feedback]] * boards + [sizes[schema.Command]] * boards
    t_fd = sum(bus_timing.fd_time_s(n) for n in full)
    up = sum(len(framing.encode_frame(_dummy(n), 0)) for n in [sizes[schema.Feedback]] * boards)
    down = sum(len(framing.encode_frame(_dummy(n), 0)) for n in full) - up
    t_serial = max(up, down) / bus_timing.USB_FULL_SPEED_BYTES_S
    return [
        ("classic CAN 1 Mbit/s, fast path only", len(classic_fast), t_fast, 1 / t_fast),
        (
            f"classic CAN 1 Mbit/s, + currents every {slow_div} SYNCs",
            len(classic_fast),
            t_fast + t_slow,
            1 / (t_fast + t_slow),
        ),
        ("CAN FD 1/5 Mbit/s", len(full), t_fd, 1 / t_fd),
        ("USB full-speed serial, 1.2 MB/s each way (framed)", len(full), t_serial, 1 / t_serial),
    ]


def _dummy(n: int) -> Record:
    return Record(0x7FF, bytes(n))


def _direction(cls: type[schema.Message]) -> str:
    if cls is schema.Sync:
        return "module -> boards and host (default); host -> board when the host is the clock"
    return cls.DIRECTION.value


def _values(message: schema.Message) -> str:
    parts = []
    for name, _ in schema.wire_fields(type(message)):
        value = getattr(message, name)
        parts.append(f"`{name}` = {value.name} ({int(value)})" if hasattr(value, "name")
                     else f"`{name}` = {value}")
    return ", ".join(parts)


def _hex(data: bytes) -> str:
    return " ".join(f"{b:02X}" for b in data)


#: the worked example of the serial framing section (a heartbeat: it has zero bytes for COBS).
EXAMPLE_SEQ = 0x2A
EXAMPLE_MESSAGE = schema.Heartbeat(
    node=3, state=schema.BoardState.OPERATIONAL, fault_word=0, uptime_ms=1234, cmd_seq=7
)


def _serial_framing() -> list[str]:
    """The serial framing section: byte layout, CRC, COBS, rules, and a worked example."""
    head = framing.MIN_FRAME - 2  # bytes before the data
    version_byte = framing.VERSION << 4
    record = codec.encode(EXAMPLE_MESSAGE)
    wire = framing.encode_frame(record, EXAMPLE_SEQ)
    frame = bytes(
        [version_byte, EXAMPLE_SEQ, record.can_id & 0xFF, record.can_id >> 8, len(record.data)]
    ) + record.data
    crc = framing.crc16(frame)
    frame_crc = frame + crc.to_bytes(2, "big")
    if framing.Deframer().feed(wire) != [record]:  # the page must match the codec
        raise AssertionError("framing example does not round-trip")
    n = len(record.data)
    return [
        "## Serial framing",
        "",
        "The USB serial link carries the same records as CAN (an 11-bit id and its data bytes),"
        " one record per frame. A frame is built as in this table, then COBS-encoded, then"
        " followed by one `0x00` delimiter byte:",
        "",
        "| offset | size | field | encoding |",
        "|---|---|---|---|",
        f"| 0 | 1 | version | `0x{version_byte:02X}`: protocol version {framing.VERSION} in the"
        " upper 4 bits; the lower 4 bits are 0 (ignored on receipt) |",
        "| 1 | 1 | seq | u8 sequence number: +1 per frame, 255 wraps to 0; each sender counts its"
        " own frames (host -> module and module -> host are two independent counters, each"
        " starting at 0 when the port opens) |",
        "| 2 | 2 | can_id | u16 little-endian: the 11-bit CAN id (`(function << 7) + node`);"
        " bits 15..11 are 0 |",
        f"| 4 | 1 | len | u8: number of data bytes, 0..{schema.MAX_DATA} |",
        "| 5 | len | data | the message's bytes, exactly as on CAN (see Messages) |",
        "| 5 + len | 2 | crc | CRC-16 over bytes 0 .. 4 + len (version, seq, can_id, len and"
        " data: everything before the CRC), **big-endian** |",
        "",
        f"CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, input and output not"
        f" reflected, no final xor; check value 0x{framing.CRC_CHECK:04X} for the ASCII bytes"
        " `123456789` (crcmod's predefined `crc-ccitt-false`; crcmod's `crc-ccitt` is a"
        " different variant). Run over a whole frame including its big-endian CRC, it gives 0.",
        "",
        "COBS (Consistent Overhead Byte Stuffing) removes every 0x00 from the frame, so a 0x00"
        " on the wire only ever ends a frame. Encoding: append a virtual 0x00 to the frame, split"
        " it after each 0x00 into runs of at most 254 non-zero bytes; write each run as one code"
        " byte (run length + 1) then the run's bytes without its 0x00; a full run of 254 bytes"
        " gets code 0xFF and consumes no 0x00. Decoding: read a code byte `c`, copy the next"
        " `c - 1` bytes, then output a 0x00 unless `c` is 0xFF or the input is used up."
        f" A valid frame is {framing.MIN_FRAME}..{framing.MAX_FRAME} bytes before COBS and at"
        f" most {framing.MAX_ENCODED} bytes after it.",
        "",
        "A receiver splits the byte stream at each 0x00 and, for each piece, checks in this"
        " order: COBS decodes; at least"
        f" {framing.MIN_FRAME} bytes; CRC; version nibble; `len` <= {schema.MAX_DATA} and"
        f" equal to the frame length - {framing.MIN_FRAME}. A piece that fails is counted and"
        " dropped, and decoding resumes after the next 0x00 (so a receiver that starts mid-frame"
        " loses one frame only). A `seq` other than the one expected does not drop the frame:"
        " with `jump = (seq - expected) mod 256`, a jump of 1..127 counts that many lost frames,"
        " 128..255 (a step back) one repeat; these are the link's loss figures.",
        "",
        "SYNC, the cycle clock, comes from the motor module by default: on serial the bridge"
        " sends SYNC to its boards and a copy up to the host, on CAN a SYNC producer on the"
        " module's bus does. The host sends SYNC itself only when it is the clock"
        " (`emu://?sync_hz=0`); a board never sends one.",
        "",
        f"### Worked example: {type(EXAMPLE_MESSAGE).__name__} of board {EXAMPLE_MESSAGE.node},"
        f" seq {EXAMPLE_SEQ}",
        "",
        f"{type(EXAMPLE_MESSAGE).__name__}: {_values(EXAMPLE_MESSAGE)}",
        "",
        "| bytes | what |",
        "|---|---|",
        f"| `{_hex(record.data)}` | data ({n} bytes, see Messages) |",
        f"| `{_hex(frame[:head])}` | version 0x{version_byte:02X}, seq 0x{EXAMPLE_SEQ:02X},"
        f" can_id 0x{record.can_id:03X} (little-endian), len {n} |",
        f"| `{_hex(crc.to_bytes(2, 'big'))}` | CRC 0x{crc:04X} over the {len(frame)} bytes"
        " before it |",
        f"| `{_hex(frame_crc)}` | the frame ({len(frame_crc)} bytes) |",
        f"| `{_hex(wire)}` | on the wire: COBS of the frame, then 0x00"
        f" ({len(wire)} bytes) |",
        "",
    ]


def render() -> str:
    """The whole reference page as Markdown."""
    out = [
        "# Wire protocol reference",
        "",
        "Generated from `protocol/schema.py` by `fo protocol --docs docs/protocol.md`;"
        " do not edit by hand.",
        "",
        f"Schema fingerprint: `0x{codec.FINGERPRINT:08X}` (CRC-32 of the canonical schema,"
        " carried in every BootUp).",
        "",
        "CAN id = `function << 7 | node` (node 1..127, 0 = broadcast). All fields little-endian;"
        " physical value = raw x scale. Full-layout messages (CAN FD, serial) carry an axis-count"
        " byte after their scalar fields, then each per-axis field for every axis in turn;"
        f" classic-layout messages always carry {CLASSIC_AXES} axis slots.",
        "",
        "## Messages",
        "",
        "| function | id (node n) | message | direction | layout | bytes | fields |",
        "|---|---|---|---|---|---|---|",
    ]
    for cls in schema.MESSAGES:
        ident = "0x000" if cls.BROADCAST and cls.FUNCTION == 0 else (
            f"0x{cls.FUNCTION << 7:03X}" if cls.BROADCAST else f"0x{cls.FUNCTION << 7:03X} + n"
        )
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        out.append(
            f"| {cls.FUNCTION} | {ident} | **{cls.__name__}**: {doc} | {_direction(cls)} |"
            f" {cls.LAYOUT.value} | {_size(cls)} | {_fields(cls)} |"
        )
    out += ["", "## Enumerations", ""]
    for enum_cls in (
        schema.NmtCommand,
        schema.BoardState,
        schema.AxisMode,
        schema.FaultBit,
        schema.ParamError,
    ):
        values = ", ".join(f"{e.name} = {int(e)}" for e in enum_cls)
        out.append(f"- **{enum_cls.__name__}**: {values}")
    out += [
        "",
        "## Parameters",
        "",
        "| index | name | type | default | range | unit | scope | access | meaning |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in schema.PARAMETERS:
        out.append(
            f"| 0x{p.index:02X} | `{p.name}` | {p.type.value} | {p.default:g} |"
            f" {p.minimum:g}..{p.maximum:g} | {p.unit} | {'axis' if p.per_axis else 'board'} |"
            f" {'rw' if p.writable else 'ro'} | {p.doc} |"
        )
    out += [
        "",
        "## Board lifecycle",
        "",
        "| state | event | next state |",
        "|---|---|---|",
    ]
    for (state, event), after in lifecycle.TRANSITIONS.items():
        out.append(f"| {state.name} | {event.value} | {after.name} |")
    out += [
        "",
        "## AS5040 word",
        "",
        "Bits 15..6 angle (10 bits, "
        f"{360 / as5040.COUNTS:.4f} deg/count), b5 OCF, b4 COF, b3 LIN, b2 MagINC, b1 MagDEC,"
        " b0 even parity. Valid: parity holds, OCF = 1, COF = 0, not (MagINC and MagDEC).",
        "",
    ]
    out += _serial_framing()
    out += [
        "## Bus budget, 6 boards x 4 axes, worst-case stuffing",
        "",
        "| link | frames per cycle | bus time per cycle | cycle limit at 100 % | at 70 % |",
        "|---|---|---|---|---|",
    ]
    for name, frames, seconds, hz in budget_rows():
        row = f"| {name} | {frames} | {seconds * 1e6:.0f} us | {hz:.0f} Hz | {0.7 * hz:.0f} Hz |"
        out.append(row)
    out.append("")
    return "\n".join(out)

