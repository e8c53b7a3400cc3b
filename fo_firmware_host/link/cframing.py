"""The serial deframer compiled: a C twin of ``protocol.framing.Deframer``, frame for frame.

How it works
------------
:data:`SOURCE` is ``Deframer._feed`` in one C loop over a whole read: split at the 0x00
delimiters, COBS decode, CRC-16/CCITT-FALSE (table-driven, the check over the frame and
its own CRC is 0), the header checks in the same order, the sequence gaps and repeats, the
counters (:data:`protocol.framing.COUNTERS`, same order), the bounded buffer of a partial
frame and the *discarding* state after an overflow, and the *joined* start (errors up to
the first delimiter uncounted, their bytes and frames counted). The state lives in one C
struct owned by the Python object.

One call per read: every valid frame is written, decoded (header, data, CRC), into one
output buffer, and a table of *groups* (offset, frames, CAN id of the first, data length)
says how they are grouped: one group per frame for :meth:`CDeframer.feed`, consecutive
frames of one function code and length as one group for :meth:`CDeframer.feed_runs`.
Python then makes a ``Record`` of each single frame and a ``FrameRun`` of each longer
group: the same list ``Deframer`` returns, with the same counters and ``last_seq``
(``tests/link/test_cframing.py`` runs both side by side on fuzzed streams).

:func:`make_deframer` gives this one when the library loads (built on first use into the
host's cache by ``fo_firmware_host.native``), else the Python ``Deframer`` (FO_NO_JIT=1, no
gcc, a failed build): the same results, slower. ``protocol/`` stays pure Python: it is
also the emulator's. The frame checks, CRC and COBS are ``protocol.framing_c.CORE``, the C
the emulator's edge (``hil_mock/framing_native.py``) builds too.

The steady cycle's calls (:class:`SteadyReceiver`, :class:`FeedbackFold`,
:class:`CommandFramer`) go through ``fo_firmware_host.fastcopy``'s ``call`` where it loads
(their arguments' addresses taken once: ctypes' conversion and call set-up per call cost
more than a short call's work), else through ctypes; the same C either way.
"""

from __future__ import annotations

import ctypes
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host import fastcopy, native
from fo_firmware_host.module.values import (
    COMMAND_RAW_PER_AMP,
    FEEDBACK_CURRENT_SCALE,
    CommandBlock,
    CommandSeqs,
    TickCommands,
    feedback_frame_dtype,
)
from protocol import codec, framing, framing_c
from protocol.framing import COUNTERS, HEAD_SIZE, MAX_DATA, MAX_ENCODED, MIN_FRAME, FrameRun
from protocol.ids import MAX_NODE, Record
from protocol.schema import AxisMode, Command, Feedback, Sync

CFLAGS = ("-O2", "-fPIC", "-shared")
_N = len(COUNTERS)

_INCLUDES: Final = "#include <errno.h>\n#include <math.h>\n#include <unistd.h>\n"
SOURCE: Final = _INCLUDES + framing_c.CORE + f"""
enum {{ COMMAND_ID = {Command.FUNCTION << 7} }};

typedef struct {{
    int64_t counters[N_COUNTERS];
    int64_t buf_len;
    int64_t discarding;
    int64_t joining;
    int64_t expected;   /* -1: none yet */
    int64_t last_seq;   /* -1: none yet */
    uint8_t buf[MAX_ENC + 8];
}} state_t;

int64_t fo_state_size(void) {{ return (int64_t)sizeof(state_t); }}

/* One delimited chunk (the buffer's partial frame prepended by the caller): checked and,
   if valid, left decoded at out[*used..]; returns its CAN id << 8 | length, or -1. */
static int64_t one_frame(state_t *s, const uint8_t *chunk, int64_t n, int64_t *cnt,
                         uint8_t *out, int64_t *used) {{
    uint8_t *frame = out + *used;
    int64_t len = check_frame(chunk, n, frame, cnt, &s->expected, &s->last_seq);
    if (len < 0) return -1;
    *used += len;
    return (int64_t)(frame[2] | (frame[3] << 8)) << 8 | frame[4];
}}

/* Feed data[0..io[0]): valid frames decoded into out (capacity >= n + MAX_ENC), groups
   of 4 int64 (offset, frames, can id, length) into groups (capacity >= n + 1 groups);
   io[1] set: consecutive frames of one function code and length form one group. Returns
   the number of groups; io[2] is set when an error counter moved. */
int64_t fo_deframe(state_t *s, const uint8_t *data, int64_t *io, uint8_t *out,
                   int64_t *groups) {{
    if (!table_ready) make_table();
    int64_t n = io[0], runs = io[1];
    int64_t scratch[N_COUNTERS] = {{0}};
    int64_t *cnt = s->joining ? scratch : s->counters;
    int64_t before = 0, after = 0;
    for (int k = CRC_ERR; k < N_COUNTERS; k++) before += s->counters[k];
    int64_t used = 0, n_groups = 0, frames = 0, run_key = -1;
    int64_t start = 0;
    s->counters[BYTES] += n;
    for (int64_t i = 0; i < n; i++) {{
        if (data[i]) continue;
        const uint8_t *chunk = data + start;
        int64_t len = i - start;
        start = i + 1;
        if (s->discarding) {{
            s->discarding = 0;
        }} else {{
            if (s->buf_len) {{
                /* the partial frame and this chunk; over MAX_ENC is oversize whatever it holds */
                if (s->buf_len + len <= MAX_ENC) {{
                    memcpy(s->buf + s->buf_len, chunk, (size_t)len);
                    chunk = s->buf;
                }} else {{
                    chunk = 0;
                }}
                len += s->buf_len;
                s->buf_len = 0;
            }}
            int64_t at = used, key;
            if (!chunk) {{ cnt[OVERSIZE]++; key = -1; }}
            else key = one_frame(s, chunk, len, cnt, out, &used);
            if (key >= 0) {{
                frames++;
                int64_t length = key & 0xFF, can_id = key >> 8;
                int64_t rkey = ((can_id >> 7) << 8) | length;
                if (runs && rkey == run_key) {{
                    groups[4 * (n_groups - 1) + 1]++;
                }} else {{
                    int64_t *g = groups + 4 * n_groups++;
                    g[0] = at; g[1] = 1; g[2] = can_id; g[3] = length;
                    run_key = runs ? rkey : -1;
                }}
            }}
        }}
        if (s->joining) {{  /* the joined head is a read of its own: no run spans it */
            s->joining = 0; cnt = s->counters; run_key = -1;
        }}
    }}
    int64_t rest = n - start;
    if (rest && !s->discarding) {{
        if (s->buf_len + rest > MAX_ENC) {{
            cnt[OVERSIZE]++;
            s->buf_len = 0;
            s->discarding = 1;
        }} else {{
            memcpy(s->buf + s->buf_len, data + start, (size_t)rest);
            s->buf_len += rest;
        }}
    }}
    s->counters[FRAMES] += frames;
    for (int k = CRC_ERR; k < N_COUNTERS; k++) after += s->counters[k];
    io[2] = after != before;
    return n_groups;
}}

/* The steady cycle's read: data[0..io[0]) is one SYNC frame (CAN id io[1], one byte: its
   counter), then io[2] Feedback frames of CAN ids ids[0..io[2]) in that order, io[3] data
   bytes each, the first two the SYNC's counter and io[4] (the axis count), then up to
   io[5] frames of other function codes than Feedback's (a heartbeat due with the SYNC, a
   BootUp, the next SYNC); every frame valid and the next in sequence, no partial frame
   before or after. Such a read is consumed as fo_deframe consumes it (counters,
   sequence); its Feedback frames are left decoded back to back in out (capacity >= n +
   MAX_ENC: a FrameRun's frames), the frames after them decoded behind, grouped as
   fo_deframe groups runs: io[6] groups of 4 int64 (offset, frames, can id, length) at
   io[7..]. Returns the SYNC counter. Any other read: -1, the state untouched (the caller
   feeds it to fo_deframe). */
int64_t fo_steady(state_t *s, const uint8_t *data, int64_t *io, const int64_t *ids,
                  uint8_t *out) {{
    if (!table_ready) make_table();
    int64_t n = io[0], boards = io[2], length = io[3], most = boards + io[5];
    if (s->joining || s->discarding || s->buf_len || s->expected < 0 || n < 1 || data[n - 1])
        return -1;
    int64_t cnt[N_COUNTERS] = {{0}};
    int64_t expected = s->expected, last_seq = s->last_seq;
    int64_t start = 0, f = 0, counter = -1, used = 0, n_groups = 0, run_key = -1;
    int64_t *groups = io + 7;
    uint8_t sync[MAX_ENC + 8];
    for (int64_t i = 0; i < n; i++) {{
        if (data[i]) continue;
        if (f > most) return -1;
        uint8_t *frame = f ? out + used : sync;
        int64_t len = check_frame(data + start, i - start, frame, cnt, &expected, &last_seq);
        start = i + 1;
        if (len < 0 || cnt[SEQ_GAPS] || cnt[SEQ_REPEATS]) return -1;
        int64_t can_id = frame[2] | (frame[3] << 8), size = frame[4];
        if (!f) {{
            if (can_id != io[1] || size != 1) return -1;
            counter = frame[HEAD];
        }} else if (f <= boards) {{
            if (can_id != ids[f - 1] || size != length || frame[HEAD] != counter
                    || frame[HEAD + 1] != io[4]) return -1;
            used += len;
        }} else {{  /* after the run: a record, or a run of its own (not a Feedback's) */
            int64_t key = ((can_id >> 7) << 8) | size;
            if ((can_id >> 7) == (ids[0] >> 7)) return -1;
            if (key == run_key) {{
                groups[4 * (n_groups - 1) + 1]++;
            }} else {{
                int64_t *g = groups + 4 * n_groups++;
                g[0] = used; g[1] = 1; g[2] = can_id; g[3] = size;
                run_key = key;
            }}
            used += len;
        }}
        f++;
    }}
    if (f <= boards) return -1;
    s->expected = expected;
    s->last_seq = last_seq;
    s->counters[BYTES] += n;
    s->counters[FRAMES] += f;
    io[6] = n_groups;
    return counter;
}}

/* One tick's Commands framed, and written: board b has node nodes[b], modes modes[b*k..]
   and setpoints sp[b*k..] (A, times raw_per_amp[0] and rounded half to even as Python's
   round); its sequence number is seqs[node] (below 0: none yet, 0), advanced once every
   frame is made; frames numbered from io[2]. io[0] boards, io[1] axes each. Returns the
   bytes framed into out, or -1 when a value does not fit (nothing framed, written or
   advanced: the caller's Python path names it). io[3] a descriptor (below 0: frame
   only): the frames written to it, io[4] the bytes written (-1: the write failed, errno
   in io[5]). */
int64_t fo_frame_commands(int64_t *io, const int64_t *nodes, int64_t *seqs,
                          const int64_t *modes, const double *sp, const double *raw_per_amp,
                          uint8_t *out) {{
    if (!table_ready) make_table();
    int64_t boards = io[0], k = io[1], fseq = io[2], o = 0;
    int64_t len = 2 + 3 * k;
    uint8_t body[HEAD + MAX_DATA + 2];
    if (k < 1 || len > MAX_DATA) return -1;
    for (int64_t b = 0; b < boards; b++) {{
        int64_t node = nodes[b], can_id = COMMAND_ID | node;
        if (node < 1 || node > 127) return -1;
        int64_t seq = seqs[node] < 0 ? 0 : seqs[node];
        body[0] = VERSION << 4; body[1] = (uint8_t)fseq;
        body[2] = (uint8_t)(can_id & 0xFF); body[3] = (uint8_t)(can_id >> 8);
        body[4] = (uint8_t)len; body[5] = (uint8_t)seq; body[6] = (uint8_t)k;
        for (int64_t a = 0; a < k; a++) {{
            int64_t m = modes[b * k + a];
            if (m < 0 || m > 255) return -1;
            body[7 + a] = (uint8_t)m;
            double raw = nearbyint(sp[b * k + a] * raw_per_amp[0]);
            if (!(raw >= -32768.0 && raw <= 32767.0)) return -1;  /* NaN too */
            uint16_t v = (uint16_t)(int16_t)raw;
            body[7 + k + 2 * a] = (uint8_t)(v & 0xFF);
            body[8 + k + 2 * a] = (uint8_t)(v >> 8);
        }}
        int64_t n = HEAD + len;
        uint16_t crc = crc16(body, n);
        body[n] = (uint8_t)(crc >> 8); body[n + 1] = (uint8_t)(crc & 0xFF);
        o += cobs_encode(body, n + 2, out + o);
        fseq = (fseq + 1) & 0xFF;
    }}
    for (int64_t b = 0; b < boards; b++) {{
        int64_t node = nodes[b];
        seqs[node] = ((seqs[node] < 0 ? 0 : seqs[node]) + 1) & 0xFF;
    }}
    if (io[3] >= 0) {{
        ssize_t w = write((int)io[3], out, (size_t)o);
        io[4] = w;
        io[5] = w < 0 ? errno : 0;
    }}
    return o;
}}

/* The steady cycle of a Feedback run into the per-axis arrays (FeedbackArrays.take,
   counts and currents_of at once): io[0] boards of io[1] axes, frames io[2] bytes apart,
   the words, motor counts and currents io[3], io[4], io[5] bytes into a frame (<u2, <i2,
   <i2). Per axis i: words[i]; valid[i] = valid_of[word] & driven[i]; counts[i] =
   counts_of[word]; the 16-bit motor counter unwrapped against raw[i] (the shortest way
   round) into motor[i], its step as rate[i]; currents[i] = raw current * scale[0]. */
static inline int64_t le16(const uint8_t *p) {{ return (int64_t)(p[0] | (p[1] << 8)); }}

int64_t fo_fold_feedback(void **p, const uint8_t *frames) {{
    /* the table: io, valid_of, counts_of, driven, words, valid, counts, raw, motor, rate,
       currents, scale (one argument: a ctypes call's cost grows with its arguments) */
    const int64_t *io = p[0], *counts_of = p[2];
    const uint8_t *valid_of = p[1], *driven = p[3];
    int64_t *words = p[4], *counts = p[6], *raw = p[7], *motor = p[8];
    uint8_t *valid = p[5];
    double *rate = p[9], *currents = p[10];
    const double *scale = p[11];
    int64_t boards = io[0], k = io[1], size = io[2];
    for (int64_t b = 0; b < boards; b++) {{
        const uint8_t *f = frames + b * size;
        for (int64_t a = 0; a < k; a++) {{
            int64_t i = b * k + a, w = le16(f + io[3] + 2 * a);
            int64_t r = (int16_t)le16(f + io[4] + 2 * a);
            int64_t step = ((r - raw[i] + 0x8000) & 0xFFFF) - 0x8000;
            words[i] = w;
            valid[i] = valid_of[w] & driven[i];
            counts[i] = counts_of[w];
            motor[i] += step;
            rate[i] = (double)step;
            raw[i] = r;
            currents[i] = (double)(int16_t)le16(f + io[5] + 2 * a) * scale[0];
        }}
    }}
    return 0;
}}
"""

_ERRORS: Final = COUNTERS[2:]
#: boards one tick may command (node ids 1..127)
_MAX_BOARDS: Final = MAX_NODE
_CURRENT: Final = int(AxisMode.CURRENT)
_OFF: Final = int(AxisMode.OFF)
#: the module's SYNC record's CAN id (node 0), a Feedback's data bytes before its axes and
#: per axis, the most bytes one read may hold to be taken as the steady cycle's
_SYNC_ID: Final = codec.encode(Sync(node=0, counter=0)).can_id
_FEEDBACK_HEAD: Final = codec.LAYOUTS[Feedback].head.size
_FEEDBACK_AXIS: Final = codec.LAYOUTS[Feedback].axis_bytes
_STEADY_MAX: Final = 8192
#: frames after the Feedback one steady read may carry (heartbeats, BootUps, a next SYNC)
_AFTER: Final = 16


def load() -> ctypes.CDLL | None:
    """The compiled deframer (built on first use), or None: run the Python one. Its
    calls keep the GIL (``native.holding_gil``: each is a microsecond or two)."""
    built = native.load_source("fo_deframe", SOURCE, CFLAGS, "the serial deframer")
    lib = None if built is None else native.holding_gil(built)
    if lib is not None:
        lib.fo_deframe.restype = ctypes.c_int64
        # no argtypes: every argument is a ctypes object or bytes (no conversion per call)
        lib.fo_state_size.restype = ctypes.c_int64
        lib.fo_fold_feedback.restype = ctypes.c_int64
        lib.fo_steady.restype = ctypes.c_int64
    return lib


class CDeframer:
    """``protocol.framing.Deframer`` in C: the same records, runs, counters and
    ``last_seq`` (``stats`` is the same dict of :data:`~protocol.framing.COUNTERS`)."""

    def __init__(self, lib: ctypes.CDLL, *, joined: bool = False) -> None:
        self._deframe = lib.fo_deframe
        self.state = ctypes.create_string_buffer(lib.fo_state_size())
        """The C state (its partial frame, sequence and counters)"""
        self._counters = (ctypes.c_int64 * (_N + 5)).from_buffer(self.state)
        self._counters[_N + 2] = int(joined)
        self._counters[_N + 3] = -1
        self._counters[_N + 4] = -1
        self._io = (ctypes.c_int64 * 3)()  # bytes fed, runs wanted; error counters moved
        self._capacity = 0
        self._grow(65536)
        self.stats: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    def _grow(self, n: int) -> None:
        self._capacity = n
        out = bytearray(n + MAX_ENCODED)
        self._out = (ctypes.c_char * len(out)).from_buffer(out)
        self._view = memoryview(out)  # slices copied out by bytes(): no ctypes call each
        self._groups = (ctypes.c_int64 * (4 * (n + 1)))()

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the newest valid frame (None before any)."""
        seq = self._counters[_N + 4]
        return None if seq < 0 else seq

    def reset(self) -> None:
        """Forget any partial frame and the sequence (e.g. after the port reopened)."""
        counters = self._counters
        counters[_N] = counters[_N + 1] = 0
        counters[_N + 3] = -1

    def feed(self, data: bytes) -> list[Record]:
        """Consume ``data``; return the valid records completed by it, in order."""
        return self._feed(data, 0)  # type: ignore[return-value]

    def feed_runs(self, data: bytes) -> list[Record | FrameRun]:
        """:meth:`feed`, with every run of two or more consecutive frames of the same
        function code and data length as one :class:`~protocol.framing.FrameRun`."""
        return self._feed(data, 1)

    def _feed(self, data: bytes, runs: int) -> list[Record | FrameRun]:
        n = len(data)
        if n > self._capacity:
            self._grow(n)
        io, groups = self._io, self._groups
        io[0] = n
        io[1] = runs
        count = self._deframe(self.state, data if type(data) is bytes else bytes(data), io,
                              self._out, groups)
        stats = self.stats
        stats["bytes"] += n
        if io[2]:
            counters = self._counters
            for k, name in enumerate(_ERRORS, 2):
                stats[name] = counters[k]
        if not count:
            return []
        g = groups[:4 * count]
        stats["frames"] += sum(g[1::4])
        return _grouped(self._view, g)


def _grouped(view: memoryview, groups: list[int]) -> list[Record | FrameRun]:
    """The records of decoded frames in ``view`` by their ``groups`` (4 integers each:
    offset, frames, CAN id, length): a ``Record`` of each single frame, a ``FrameRun``
    of each longer group."""
    records: list[Record | FrameRun] = []
    for k in range(0, len(groups), 4):
        offset, frames, can_id, length = groups[k:k + 4]
        if frames == 1:
            start = offset + HEAD_SIZE
            records.append(Record(can_id, bytes(view[start:start + length])))
        else:
            end = offset + frames * (MIN_FRAME + length)
            records.append(FrameRun(can_id >> 7, length, frames, bytes(view[offset:end])))
    return records


class CommandFramer:
    """One tick's Commands (``BoardCommand``: node, setpoints, modes) straight to the bytes
    ``protocol.framing.encode_frames`` gives for the records ``ModuleCore.encode_commands``
    makes of them: the command encode (sequence, modes, setpoints rounded to raw units),
    header, CRC, COBS and delimiters in one C call, which also writes them (:meth:`send`)."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        self._frame = lib.fo_frame_commands
        self._frame.restype = ctypes.c_int64
        self._io = (ctypes.c_int64 * 6)()
        self._raw_per_amp = (ctypes.c_double * 1)(COMMAND_RAW_PER_AMP)
        self._nodes = (ctypes.c_int64 * _MAX_BOARDS)()
        self._modes = (ctypes.c_int64 * (_MAX_BOARDS * MAX_DATA))()
        self._setpoints = (ctypes.c_double * (_MAX_BOARDS * MAX_DATA))()
        out = bytearray(_MAX_BOARDS * 2 * MAX_ENCODED)
        self._out = (ctypes.c_char * len(out)).from_buffer(out)
        self._view = memoryview(out)
        self._sp = np.frombuffer(memoryview(self._setpoints), dtype=np.float64)
        self._md = np.frombuffer(memoryview(self._modes), dtype=np.int64)
        self._loaded: tuple[int, ...] | None = None
        """The node tuple in the buffers (a block's, checked when it was loaded)"""
        self._k = 0
        self._all_on = 0
        """Axes whose modes in the buffer are all CURRENT (a block without OFF axes)"""
        self._off: NDArray[np.bool_] | None = None
        """A read-only OFF mask owning its data whose modes are in the buffer"""
        self._seqs: tuple[CommandSeqs, Any, int] | None = None
        self._fast = fastcopy.load()
        self._addresses = tuple(fastcopy.address(a) for a in (
            self._frame, self._io, self._nodes, self._modes, self._setpoints,
            self._raw_per_amp, self._out))
        self._sp_specs: dict[int, bytes] = {}
        """``fastcopy``'s spec of the first n setpoints, by n"""

    def frame(self, commands: TickCommands, seqs: CommandSeqs, frame_seq: int) -> bytes | None:
        """The wire bytes of ``commands`` (Command sequence numbers from ``seqs`` by node,
        advanced in place; frames numbered from ``frame_seq``), or None (nothing changed)
        where the record path must run: axis counts that differ or do not fit a record, a
        node, mode or setpoint out of range (that path raises its error). A
        :class:`CommandBlock` is copied from its arrays, without tuples."""
        n = self._framed(commands, seqs, frame_seq, -1)
        return None if n < 0 else bytes(self._view[:n])

    def send(self, commands: TickCommands, seqs: CommandSeqs, frame_seq: int, fd: int
             ) -> tuple[int, int] | None:
        """:meth:`frame`, and the bytes written to ``fd`` in the same C call: (bytes
        framed, bytes written or minus the write's errno), or None (nothing framed or
        written). :meth:`unsent` is what the write left."""
        n = self._framed(commands, seqs, frame_seq, fd)
        if n < 0:
            return None
        io = self._io
        return n, io[4] if io[4] >= 0 else -io[5]

    def unsent(self, written: int, framed: int) -> bytes:
        """The bytes of the frames sent last from ``written`` to ``framed``."""
        return bytes(self._view[written:framed])

    def _framed(self, commands: TickCommands, seqs: CommandSeqs, frame_seq: int, fd: int) -> int:
        boards = len(commands)
        if not 0 < boards <= _MAX_BOARDS or not self._load(commands, boards):
            return -1
        cached = self._seqs
        if cached is None or cached[0] is not seqs:
            array = (ctypes.c_int64 * len(seqs.array)).from_buffer(seqs.array)
            cached = self._seqs = (seqs, array, fastcopy.address(array))
        io = self._io
        io[0], io[1], io[2], io[3] = boards, self._k, frame_seq, fd
        fast = self._fast
        if fast is not None:
            frame, io_at, nodes, modes, setpoints, raw_per_amp, out = self._addresses
            framed: int = fast.call(frame, io_at, nodes, cached[2], modes, setpoints,
                                    raw_per_amp, out)
            return framed
        return int(self._frame(io, self._nodes, cached[1], self._modes, self._setpoints,
                               self._raw_per_amp, self._out))

    def _load(self, commands: TickCommands, boards: int) -> bool:
        """``commands``' nodes, modes and setpoints into the C buffers (False: the record
        path's). A block's node tuple is checked once, its modes written only when an axis
        is OFF or was."""
        if isinstance(commands, CommandBlock):
            nodes: Any = commands.nodes
            n = commands.setpoints.size
            if nodes is not self._loaded:
                self._loaded = None
                k = n // boards
                if k * boards != n or len(set(nodes)) != boards or n > len(self._sp):
                    return False
                try:
                    self._nodes[:boards] = nodes
                except TypeError:
                    return False
                self._loaded, self._k, self._all_on, self._off = nodes, k, 0, None
            elif n != self._k * boards:
                self._loaded = None
                return self._load(commands, boards)
            fast = self._fast
            if fast is not None:
                spec = self._sp_specs.get(n)
                if spec is None:
                    spec = self._sp_specs[n] = fastcopy.spec(1, (self._sp[:n], 0))
                if not fast.put(spec, 0, commands.setpoints):
                    self._sp[:n] = commands.setpoints
            else:
                self._sp[:n] = commands.setpoints
            off = commands.off
            if off is None:
                if self._all_on != n:
                    self._md[:n] = _CURRENT
                    self._all_on, self._off = n, None
            elif off is not self._off:  # (a read-only mask, the loop's OFF block's, is kept)
                np.copyto(self._md[:n], np.where(off, _OFF, _CURRENT))
                # kept only where it owns its data: a read-only view's base may still change
                kept = off.flags.owndata and not off.flags.writeable
                self._all_on, self._off = 0, off if kept else None
            return True
        self._loaded, self._all_on, self._off = None, 0, None
        k = len(commands[0].setpoints)
        nodes = [c.node for c in commands]
        if len(set(nodes)) != boards or not all(
                len(c.setpoints) == k and len(c.modes) == k for c in commands):
            return False
        flat: list[Any] = [x for c in commands for x in c.setpoints]
        modes: list[Any] = [m for c in commands for m in c.modes]
        try:
            self._setpoints[:boards * k] = flat
            self._modes[:boards * k] = modes
            self._nodes[:boards] = nodes
        except TypeError:
            return False
        self._k = k
        return True


class FeedbackFold:
    """The steady cycle of ``FeedbackArrays``: one Feedback run of ``boards`` boards of
    ``k`` axes (every board, in node order) into per-axis arrays in one C call. The
    arrays (numpy views of C buffers, rewritten by each call): ``words``, ``valid``,
    ``counts``, ``currents`` (A), and the motor counts unwrapped: ``raw`` (the last 16-bit
    counts, read and written), ``motor`` (advanced in place by each step), ``rate`` (the
    step). The same integers and floats as the numpy path of ``FeedbackArrays.take``."""

    def __init__(self, lib: ctypes.CDLL, boards: int, k: int, valid_of: NDArray[np.bool_],
                 counts_of: NDArray[np.int64], driven: NDArray[np.bool_]) -> None:
        self._fold = lib.fo_fold_feedback
        frame: Any = feedback_frame_dtype(k)
        payload, data = frame.fields["data"][:2]
        offsets = [data + payload.fields[name][1]
                   for name in ("words", "motor_counts", "currents")]
        self._io = (ctypes.c_int64 * 6)(boards, k, frame.itemsize, *offsets)
        self._valid_of = (ctypes.c_uint8 * valid_of.size).from_buffer_copy(
            valid_of.astype(np.uint8).tobytes())
        self._counts_of = (ctypes.c_int64 * counts_of.size).from_buffer_copy(
            counts_of.astype(np.int64).tobytes())
        n = boards * k
        self._driven = (ctypes.c_uint8 * n).from_buffer_copy(driven.astype(np.uint8).tobytes())
        self._scale = (ctypes.c_double * 1)(FEEDBACK_CURRENT_SCALE)
        self._words, self._raw, self._motor, self._counts = (
            (ctypes.c_int64 * n)() for _ in range(4))
        self._rate, self._currents = ((ctypes.c_double * n)() for _ in range(2))
        self._valid = (ctypes.c_uint8 * n)()
        self._table = (ctypes.c_void_p * 12)(*(ctypes.addressof(a) for a in (
            self._io, self._valid_of, self._counts_of, self._driven, self._words, self._valid,
            self._counts, self._raw, self._motor, self._rate, self._currents, self._scale)))
        self.words = np.frombuffer(memoryview(self._words), dtype=np.int64)
        self.valid = np.frombuffer(memoryview(self._valid), dtype=np.bool_)
        self.counts = np.frombuffer(memoryview(self._counts), dtype=np.int64)
        self.raw = np.frombuffer(memoryview(self._raw), dtype=np.int64)
        self.motor = np.frombuffer(memoryview(self._motor), dtype=np.int64)
        self.rate = np.frombuffer(memoryview(self._rate), dtype=np.float64)
        self.currents = np.frombuffer(memoryview(self._currents), dtype=np.float64)
        self._fast = fastcopy.load()
        self._call = (fastcopy.address(self._fold), fastcopy.address(self._table))

    def __call__(self, frames: bytes) -> None:
        """Fold ``frames`` (a ``FrameRun``'s, ``boards`` Feedback frames of ``k`` axes)."""
        fast = self._fast
        if fast is not None and type(frames) is bytes:
            fast.call(*self._call, frames)
        else:
            self._fold(self._table, frames)

    def copies(self) -> tuple[NDArray[np.int64], NDArray[np.bool_], NDArray[np.int64],
                              NDArray[np.float64]]:
        """New copies of the unwrapped motor counts, the verdicts, the counts and the
        currents of the last fold (in one ``fastcopy`` call where it loads)."""
        fast = self._fast
        got = None if fast is None else fast.copies(self.motor, self.valid, self.counts,
                                                     self.currents)
        if got is None:
            got = (self.motor.copy(), self.valid.copy(), self.counts.copy(),
                   self.currents.copy())
        return got


class SteadyReceiver:
    """The steady cycle's read in one C call: one SYNC, then the Feedback of ``nodes`` (in
    that order, ``n_axes`` axes each) for its counter, then up to :data:`_AFTER` frames
    that are not Feedback (a heartbeat due with this SYNC, say), every frame valid and in
    sequence, nothing else. :meth:`take` consumes such a read into a :class:`CDeframer`'s
    state as its ``feed_runs`` would (the same counters and sequence) and returns the
    counter; any other read it leaves untouched (-1) for ``feed_runs``. :meth:`records`
    are the records ``feed_runs`` gives for the read taken (a ``Record``, a ``FrameRun``,
    then :meth:`after`'s)."""

    def __init__(self, lib: ctypes.CDLL, nodes: tuple[int, ...], n_axes: int) -> None:
        if len(nodes) < 2 or n_axes < 1:
            raise ValueError("the steady read needs two boards or more, of one axis or more")
        self._steady = lib.fo_steady
        self.nodes, self.n_axes = nodes, n_axes
        self.length = _FEEDBACK_HEAD + n_axes * _FEEDBACK_AXIS
        self.frames_per_read = len(nodes) + 1
        self._io = (ctypes.c_int64 * (7 + 4 * _AFTER))(
            0, _SYNC_ID, len(nodes), self.length, n_axes, _AFTER)
        self._ids = (ctypes.c_int64 * len(nodes))(
            *[Feedback.FUNCTION << 7 | node for node in nodes])
        out = bytearray(_STEADY_MAX + MAX_ENCODED)
        self._out = (ctypes.c_char * len(out)).from_buffer(out)
        self._view = memoryview(out)
        self._size = len(nodes) * (MIN_FRAME + self.length)
        self._fast = fastcopy.load()
        self._addresses = (fastcopy.address(self._steady), fastcopy.address(self._io),
                           fastcopy.address(self._ids), fastcopy.address(self._out))
        self._state: tuple[CDeframer, int] | None = None
        """The deframer of the last read taken and its state's address"""

    def take(self, deframer: CDeframer, data: bytes) -> int:
        """The SYNC counter of ``data`` consumed as the steady cycle's read, or -1 (nothing
        consumed)."""
        n = len(data)
        if n > _STEADY_MAX:
            return -1
        io = self._io
        io[0] = n
        fast = self._fast
        if fast is not None and type(data) is bytes:
            state = self._state
            if state is None or state[0] is not deframer:
                state = self._state = (deframer, fastcopy.address(deframer.state))
            steady, io_at, ids_at, out_at = self._addresses
            counter: int = fast.call(steady, state[1], data, io_at, ids_at, out_at)
        else:
            counter = self._steady(deframer.state, data, io, self._ids, self._out)
        if counter >= 0:
            stats = deframer.stats
            stats["bytes"] += n
            frames = self.frames_per_read
            if io[6]:
                frames += sum(io[8:7 + 4 * io[6]:4])
            stats["frames"] += frames
        return counter

    def frames(self) -> bytes:
        """The Feedback frames of the read taken last, decoded back to back."""
        return bytes(self._view[:self._size])

    def after(self) -> list[Record | FrameRun]:
        """The records ``feed_runs`` gives for the frames after the Feedback in the read
        taken last (none in most reads)."""
        count = self._io[6]
        return _grouped(self._view, self._io[7:7 + 4 * count]) if count else []

    def records(self, counter: int, frames: bytes) -> list[Record | FrameRun]:
        """What ``feed_runs`` returns for the read of SYNC ``counter`` and ``frames`` (the
        read taken last)."""
        return [Record(_SYNC_ID, bytes((counter,))),
                FrameRun(Feedback.FUNCTION, self.length, len(self.nodes), frames),
                *self.after()]


Deframer = framing.Deframer | CDeframer


def make_deframer(*, joined: bool = False) -> Deframer:
    """The compiled deframer if it loads, else ``protocol.framing.Deframer``."""
    lib = load()
    return framing.Deframer(joined=joined) if lib is None else CDeframer(lib, joined=joined)


def command_framer() -> CommandFramer | None:
    """The compiled command framer, or None (FO_NO_JIT=1, no gcc: the record path)."""
    lib = load()
    return None if lib is None else CommandFramer(lib)


def steady_receiver(nodes: tuple[int, ...], n_axes: int) -> SteadyReceiver | None:
    """The compiled steady read, or None (FO_NO_JIT=1, no gcc: the deframer's path)."""
    lib = load()
    return None if lib is None else SteadyReceiver(lib, nodes, n_axes)


def feedback_fold(boards: int, k: int, valid_of: NDArray[np.bool_],
                  counts_of: NDArray[np.int64], driven: NDArray[np.bool_]) -> FeedbackFold | None:
    """The compiled feedback fold, or None (FO_NO_JIT=1, no gcc: the numpy path)."""
    lib = load()
    return None if lib is None else FeedbackFold(lib, boards, k, valid_of, counts_of, driven)


__all__ = ["CDeframer", "CommandFramer", "Deframer", "FeedbackFold", "SteadyReceiver",
           "command_framer", "feedback_fold", "load", "make_deframer", "steady_receiver"]
