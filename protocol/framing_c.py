"""The serial framing's rules as a C source fragment, for its compiled twins.

How it works. :data:`CORE` is C text, not code that runs here: the constants, the
CRC-16/CCITT-FALSE table, COBS encode and decode, and ``check_frame``, one delimited chunk
checked in :class:`~protocol.framing.Deframer`'s order (size, COBS, minimum length, CRC,
version, length field and id) with the sequence gaps and repeats. The host's deframer and
command framer (``fo_firmware_host/link/cframing.py``, ctypes) and the emulator's edge
(``hil_mock/framing_native.py``, an extension module) each build it into their own library
(``hil_mock`` may not import ``fo_firmware_host``): one copy of the rules beside
:mod:`protocol.framing`, which both test against. Include it after ``<Python.h>`` where that
is needed (it must come first).
"""

from __future__ import annotations

from typing import Final

from protocol.framing import COUNTERS, HEAD_SIZE, MAX_DATA, MAX_ENCODED, VERSION

_IDX: Final = {name: k for k, name in enumerate(COUNTERS)}

CORE: Final = f"""
#include <stdint.h>
#include <string.h>

enum {{ N_COUNTERS = {len(COUNTERS)}, MAX_ENC = {MAX_ENCODED}, HEAD = {HEAD_SIZE},
       MAX_DATA = {MAX_DATA}, VERSION = {VERSION} }};
enum {{ FRAMES = {_IDX["frames"]}, BYTES = {_IDX["bytes"]}, CRC_ERR = {_IDX["crc_errors"]},
       COBS_ERR = {_IDX["cobs_errors"]}, TRUNC = {_IDX["truncated"]},
       OVERSIZE = {_IDX["oversize"]}, BAD_VERSION = {_IDX["bad_version"]},
       BAD_LENGTH = {_IDX["bad_length"]}, SEQ_GAPS = {_IDX["seq_gaps"]},
       SEQ_REPEATS = {_IDX["seq_repeats"]} }};

static uint16_t table[256];
static int table_ready = 0;

static void make_table(void) {{
    for (int b = 0; b < 256; b++) {{
        uint16_t c = (uint16_t)(b << 8);
        for (int k = 0; k < 8; k++)
            c = (c & 0x8000) ? (uint16_t)((c << 1) ^ 0x1021) : (uint16_t)(c << 1);
        table[b] = c;
    }}
    table_ready = 1;
}}

static uint16_t crc16(const uint8_t *p, int64_t n) {{
    uint16_t crc = 0xFFFF;
    for (int64_t k = 0; k < n; k++)
        crc = (uint16_t)((crc << 8) ^ table[((crc >> 8) ^ p[k]) & 0xFF]);
    return crc;
}}

/* COBS encode of src[0..n) and the delimiter into dst (what cobs.encode gives, then 0x00);
   the bytes written. */
static int64_t cobs_encode(const uint8_t *src, int64_t n, uint8_t *dst) {{
    int64_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (int64_t i = 0; i < n; i++) {{
        if (src[i] == 0) {{
            dst[code_at] = code; code_at = o++; code = 1;
        }} else {{
            dst[o++] = src[i];
            if (++code == 0xFF && i + 1 < n) {{ dst[code_at] = code; code_at = o++; code = 1; }}
        }}
    }}
    dst[code_at] = code;
    dst[o++] = 0;
    return o;
}}

/* COBS decode of src[0..n) (n >= 1) into dst; the decoded length, or -1 (cobs.decode's
   errors). */
static int64_t cobs_decode(const uint8_t *src, int64_t n, uint8_t *dst) {{
    int64_t i = 0, o = 0;
    while (1) {{
        int64_t code = src[i];
        if (code == 0) return -1;
        i++;
        int64_t end = i + code - 1;
        if (end > n) return -1;
        for (int64_t k = i; k < end; k++) {{ if (!src[k]) return -1; dst[o++] = src[k]; }}
        i = end;
        if (i < n) {{ if (code < 0xFF) dst[o++] = 0; }}
        else break;
    }}
    return o;
}}

/* One delimited chunk checked as Deframer._feed does, decoded into frame (room for MAX_ENC
   bytes): its decoded length (header, data, CRC), or -1, counted in cnt under its reason.
   *expected and *last_seq: the sequence state (-1: none yet). */
static int64_t check_frame(const uint8_t *chunk, int64_t n, uint8_t *frame, int64_t *cnt,
                           int64_t *expected, int64_t *last_seq) {{
    if (n > MAX_ENC) {{ cnt[OVERSIZE]++; return -1; }}
    if (!n) return -1;
    int64_t len = cobs_decode(chunk, n, frame);
    if (len < 0) {{ cnt[COBS_ERR]++; return -1; }}
    int64_t size = len - 2;
    if (size < HEAD) {{ cnt[TRUNC]++; return -1; }}
    if (crc16(frame, len)) {{ cnt[CRC_ERR]++; return -1; }}
    int64_t seq = frame[1], can_id = frame[2] | (frame[3] << 8), length = frame[4];
    if ((frame[0] >> 4) != VERSION) {{ cnt[BAD_VERSION]++; return -1; }}
    if (length > MAX_DATA || can_id > 0x7FF || size != HEAD + length) {{
        cnt[size < HEAD + length ? TRUNC : BAD_LENGTH]++;
        return -1;
    }}
    if (*expected >= 0 && seq != *expected) {{
        int64_t jump = (seq - *expected) & 0xFF;
        if (jump < 0x80) cnt[SEQ_GAPS] += jump; else cnt[SEQ_REPEATS]++;
    }}
    *expected = (seq + 1) & 0xFF;
    *last_seq = seq;
    return len;
}}
"""

__all__ = ["CORE"]
