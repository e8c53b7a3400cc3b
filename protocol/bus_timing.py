"""Time a frame takes on the wire: classic CAN, CAN FD and the USB serial bridge.

Pure arithmetic, shared by the emulator's bus model, the docs' budget table
and the link benchmark's ratios. Classic CAN with an 11-bit id carries
47 + 8n bits, of which the 34 + 8n from SOF to CRC are bit-stuffed (worst
case one stuff bit per 4 after the first). CAN FD sends arbitration and the
tail at the nominal rate and the data phase (ESI, DLC, data, stuff count,
CRC with its fixed stuff bits) at the data rate.
"""

from __future__ import annotations

#: usable USB full-speed bulk throughput each way; a CDC port ignores its nominal baud.
USB_FULL_SPEED_BYTES_S = 1.2e6

#: data lengths a CAN FD frame can have.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_length(n: int) -> int:
    """The CAN FD frame length that holds ``n`` data bytes (padding up)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"{n} bytes do not fit a CAN FD frame")


def classic_bits(n: int, *, worst_case: bool = True) -> int:
    """Bits of a classic CAN frame with ``n`` (0..8) data bytes, with worst-case stuffing."""
    if not 0 <= n <= 8:
        raise ValueError(f"{n} bytes do not fit a classic CAN frame")
    stuffed = 34 + 8 * n
    return 47 + 8 * n + ((stuffed - 1) // 4 if worst_case else 0)


def classic_time_s(n: int, bitrate: float = 1e6, *, worst_case: bool = True) -> float:
    """Seconds a classic CAN frame of ``n`` data bytes occupies the bus."""
    return classic_bits(n, worst_case=worst_case) / bitrate


def fd_time_s(
    n: int, bitrate: float = 1e6, data_bitrate: float = 5e6, *, worst_case: bool = True
) -> float:
    """Seconds a CAN FD frame (bit-rate switched) with ``n`` data bytes occupies the bus."""
    length = fd_length(n)
    arbitration = 1 + 11 + 1 + 1 + 1 + 1 + 1  # SOF, id, RRS, IDE, FDF, res, BRS
    tail = 1 + 2 + 7 + 3  # CRC delimiter, ACK, EOF, IFS
    crc = 17 if length <= 16 else 21
    dynamic = 1 + 4 + 8 * length  # ESI, DLC, data: dynamically stuffed
    fixed = 4 + crc  # stuff count + CRC: one fixed stuff bit per 4
    data_bits = dynamic + fixed + (fixed + 3) // 4 + ((dynamic - 1) // 4 if worst_case else 0)
    arb_stuff = (arbitration - 1) // 4 if worst_case else 0
    return (arbitration + arb_stuff + tail) / bitrate + data_bits / data_bitrate
