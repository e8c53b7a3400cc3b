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
    classic_fast = [sync] + [sizes[schema.FeedbackAngles]] * boards + [
        sizes[schema.CommandSetpoints]
    ] * boards
    t_fast = sum(bus_timing.classic_time_s(n) for n in classic_fast)
    t_slow = 2 * boards * bus_timing.classic_time_s(8) / slow_div
    full = [sync] + [sizes[schema.Feedback]] * boards + [sizes[schema.Command]] * boards
    t_fd = sum(bus_timing.fd_time_s(n) for n in full)
    up = sum(len(framing.encode_frame(_dummy(n), 0)) for n in [sizes[schema.Feedback]] * boards)
    down = sum(len(framing.encode_frame(_dummy(n), 0)) for n in full) - up
    t_serial = max(up, down) / bus_timing.USB_FULL_SPEED_BYTES_S
    return [
        ("classic CAN 1 Mbit/s, fast path only", len(classic_fast), t_fast, 1 / t_fast),
        (
            f"classic CAN 1 Mbit/s, + slow frames every {slow_div} SYNCs",
            len(classic_fast),
            t_fast + t_slow,
            1 / (t_fast + t_slow),
        ),
        ("CAN FD 1/5 Mbit/s", len(full), t_fd, 1 / t_fd),
        ("USB full-speed serial, 1.2 MB/s each way (framed)", len(full), t_serial, 1 / t_serial),
    ]


def _dummy(n: int) -> Record:
    return Record(0x7FF, bytes(n))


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
            f"| {cls.FUNCTION} | {ident} | **{cls.__name__}**: {doc} | {cls.DIRECTION.value} |"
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
        "## Serial framing",
        "",
        "`COBS(version<<4 | seq | can_id u16 | len u8 | data | CRC-16) 0x00`;"
        f" CRC {framing.CRC_NAME} (check 0x{framing.CRC_CHECK:04X}), big-endian;"
        f" frame version {framing.VERSION}; at most {framing.MAX_ENCODED} encoded bytes.",
        "",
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

