"""The framed binary protocol between the host and a serial DAQ (pure code, no I/O).

Both directions use one frame layout. All multi-byte fields are little-endian::

    offset  size  field   meaning
    ------  ----  ------  ------------------------------------------------------------
    0       2     sync    0xA5 0x5A
    2       1     type    0x01 = sample frame (DAQ → host),
                          0x02 = command frame (host → DAQ); other values are invalid
    3       1     n       number of values, 1 … 16
    4       4     seq     uint32: the sender's frame counter, from 1, +1 per frame, wraps
                          at 2**32
    8       4     ref     uint32: sample frame: seq of the newest command frame the DAQ had
                                  applied when it took the sample (0: none yet);
                          command frame: seq of the newest sample frame the host had
                                  received when it sent the command (0: none yet)
    12      4·n   values  n × float32 (IEEE 754): sample frame: the channel values in the
                          order of the configured channels, physical units;
                          command frame: the actuator commands in volts
    12+4·n  2     crc     uint16: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no
                          reflection, no final XOR) over bytes 2 … 11+4·n (type … values)

A frame is ``14 + 4·n`` bytes: 22 bytes for the two channels force_n and position_mm,
18 bytes for one command. The line is 8 data bits, no parity, 1 stop bit, no flow
control, at ``backend.serial.baudrate`` (default 921 600 baud); at 400 samples/s the
sample stream is 8.8 kB/s. The sample time on the DAQ clock is ``seq × sample_period_s``.
The DAQ sends one sample frame per sample period and applies the newest valid command
frame at its next sample; it acknowledges commands only through ``ref``. The CRC check
value (the CRC of the ASCII bytes ``123456789``) is 0x29B1.

The receiver decodes incrementally with :class:`FrameDecoder`. It never raises on bad input:

- it hunts for the sync bytes and drops what comes before them; each loss of framing
  that is later recovered counts one *resync*;
- a header with an invalid type or count is a false sync, and the hunt goes on one byte on;
- a CRC failure counts one *crc_error*, unless another plausible header (sync, valid
  type and count) starts inside the failed frame's span: then the failed frame was cut
  short by the next one and counts one *truncated*;
- every frame type has its own sequence: a forward step of ``d`` (``1 ≤ d ≤ SEQ_WINDOW``,
  modulo 2**32) counts ``d − 1`` *lost_frames*; a repeated ``seq`` is a *duplicate* and
  is dropped; any other step (backwards, or forwards beyond the plausible window of
  ``SEQ_WINDOW`` frames: a restarted peer, a corrupted or forged counter) is a
  *seq_restart*: the sequence starts again at that frame, which is accepted, and nothing
  is counted lost;
- a frame with a non-finite value, a value outside ``value_range`` or the wrong number of
  values is *rejected* (not returned); it still counts for the sequence, so a rejected
  sample shows up downstream as a gap, never as a false "lost" count here.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, fields

SYNC = b"\xa5\x5a"
HEADER_LEN = 12
CRC_LEN = 2
MAX_VALUES = 16
SEQ_MODULO = 1 << 32
#: The largest forward sequence step taken as lost frames: 2**16 frames, nearly three
#: minutes of a 400 Hz stream. A longer jump cannot be frames lost on a live link.
SEQ_WINDOW = 1 << 16

_HEADER = struct.Struct("<2sBBII")
_CRC = struct.Struct("<H")
_VALUE_FORMATS = {n: struct.Struct(f"<{n}f") for n in range(1, MAX_VALUES + 1)}


class FrameType(enum.IntEnum):
    """The ``type`` byte of a frame."""

    SAMPLE = 0x01
    COMMAND = 0x02


class ProtocolError(ValueError):
    """A frame cannot be encoded (wrong count, sequence number or unrepresentable value)."""


def frame_length(n_values: int) -> int:
    """Total length in bytes of a frame carrying ``n_values`` values."""
    return HEADER_LEN + 4 * n_values + CRC_LEN


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (table-driven, one lookup per byte).

    Pass a previous result as ``crc`` to continue a CRC over more data.
    """
    table = CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame.

    Attributes
    ----------
    kind:
        Sample frame (DAQ → host) or command frame (host → DAQ).
    seq:
        The sender's frame counter (uint32).
    ref:
        The newest frame of the other direction the sender had seen (uint32).
    values:
        The channel values (sample) or commands in volts (command).
    """

    kind: FrameType
    seq: int
    ref: int
    values: tuple[float, ...]

    def encode(self) -> bytes:
        """The frame's bytes on the wire."""
        return encode_frame(self.kind, self.seq, self.values, ref=self.ref)


def encode_frame(kind: FrameType, seq: int, values: Sequence[float], *, ref: int = 0) -> bytes:
    """Encode one frame.

    Raises
    ------
    ProtocolError
        If the value count is outside 1 … 16, ``seq`` or ``ref`` is not a uint32, or a
        value does not fit a float32.
    """
    n = len(values)
    if not 1 <= n <= MAX_VALUES:
        raise ProtocolError(f"frame has {n} values; expected 1 to {MAX_VALUES}")
    for name, number in (("seq", seq), ("ref", ref)):
        if not 0 <= number < SEQ_MODULO:
            raise ProtocolError(f"{name}: got {number}; expected an unsigned 32-bit integer")
    try:
        body = _HEADER.pack(SYNC, int(kind), n, seq, ref) + _VALUE_FORMATS[n].pack(*values)
    except (OverflowError, struct.error) as err:
        raise ProtocolError(f"values {tuple(values)!r} do not fit float32 ({err})") from None
    return body + _CRC.pack(crc16_ccitt_false(memoryview(body)[2:]))


def encode_sample(seq: int, values: Sequence[float], *, ref: int = 0) -> bytes:
    """Encode a DAQ → host sample frame."""
    return encode_frame(FrameType.SAMPLE, seq, values, ref=ref)


def encode_command(seq: int, values: Sequence[float], *, ref: int = 0) -> bytes:
    """Encode a host → DAQ command frame."""
    return encode_frame(FrameType.COMMAND, seq, values, ref=ref)


@dataclass(slots=True)
class DecoderStats:
    """Counters of a :class:`FrameDecoder` (see the module docstring for their meaning)."""

    frames: int = 0
    bytes_in: int = 0
    garbage_bytes: int = 0
    resyncs: int = 0
    crc_errors: int = 0
    truncated: int = 0
    lost_frames: int = 0
    duplicates: int = 0
    seq_restarts: int = 0
    rejected_frames: int = 0
    rejected_values: int = 0
    wrong_length: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class FrameDecoder:
    """Incremental decoder: feed it bytes as they arrive, get complete valid frames back.

    Parameters
    ----------
    value_range:
        ``(low, high)``: a frame with a value outside it is rejected. Non-finite values
        are always rejected.
    n_values:
        If given, a frame with another value count is rejected (counted ``wrong_length``).
    """

    __slots__ = ("value_range", "n_values", "stats", "_buf", "_out_of_sync", "_last_seq")

    def __init__(self, value_range: tuple[float, float] | None = None, n_values: int | None = None) -> None:
        if value_range is not None:
            low, high = (float(v) for v in value_range)
            if not low < high:
                raise ProtocolError(f"value_range: got {value_range!r}; expected (low, high) with low < high")
            value_range = (low, high)
        self.value_range = value_range
        self.n_values = n_values
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._out_of_sync = False
        self._last_seq: dict[int, int] = {}  # frame type -> last seq seen

    def reset_buffer(self, *, sequences: bool = False) -> None:
        """Forget buffered partial input (after a reconnect or a deliberate flush).

        Counters stay. With ``sequences=True`` the next frame of each type also starts a
        new sequence, so input flushed on purpose is not counted as lost.
        """
        self._buf.clear()
        self._out_of_sync = False
        if sequences:
            self._last_seq.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Append ``data`` to the stream and return every complete valid frame in it."""
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Frame] = []
        i = 0
        end = len(buf)
        while True:
            j = buf.find(SYNC, i)
            if j < 0:
                # Keep a trailing first sync byte: its partner may come with the next chunk.
                keep_from = end - 1 if end > i and buf[end - 1] == SYNC[0] else end
                self._skip(keep_from - i)
                i = keep_from
                break
            self._skip(j - i)
            i = j
            if end - i < 4:
                break
            kind, n = buf[i + 2], buf[i + 3]
            if kind not in _KINDS or not 1 <= n <= MAX_VALUES:
                self._skip(1)
                i += 1
                continue
            length = HEADER_LEN + 4 * n + CRC_LEN
            if end - i < length:
                break
            stored = buf[i + length - 2] | (buf[i + length - 1] << 8)
            if crc16_ccitt_false(memoryview(buf)[i + 2 : i + length - 2]) != stored:
                cut_short = _header_inside(buf, i, length)
                if cut_short is None:
                    break  # a sync at the very end: its header decides, wait for it
                if cut_short:
                    self.stats.truncated += 1
                else:
                    self.stats.crc_errors += 1
                self._skip(1)
                i += 1
                continue
            frame = self._parse(buf, i, kind, n)
            i += length
            if frame is not None:
                out.append(frame)
        del buf[:i]
        return out

    # -- internals ---------------------------------------------------------------
    def _skip(self, count: int) -> None:
        if count > 0:
            self.stats.garbage_bytes += count
            self._out_of_sync = True

    def _parse(self, buf: bytearray, i: int, kind: int, n: int) -> Frame | None:
        _, _, _, seq, ref = _HEADER.unpack_from(buf, i)
        values = _VALUE_FORMATS[n].unpack_from(buf, i + HEADER_LEN)
        if self._out_of_sync:
            self.stats.resyncs += 1
            self._out_of_sync = False
        if not self._track_seq(kind, seq):
            return None
        if self.n_values is not None and n != self.n_values:
            self.stats.wrong_length += 1
            self.stats.rejected_frames += 1
            return None
        bad = self._count_bad_values(values)
        if bad:
            self.stats.rejected_values += bad
            self.stats.rejected_frames += 1
            return None
        self.stats.frames += 1
        return Frame(FrameType(kind), seq, ref, values)

    def _track_seq(self, kind: int, seq: int) -> bool:
        last = self._last_seq.get(kind)
        self._last_seq[kind] = seq
        if last is None:
            return True
        delta = (seq - last) % SEQ_MODULO
        if delta == 0:
            self.stats.duplicates += 1
            return False
        if delta <= SEQ_WINDOW:
            self.stats.lost_frames += delta - 1
        else:
            self.stats.seq_restarts += 1
        return True

    def _count_bad_values(self, values: tuple[float, ...]) -> int:
        if self.value_range is None:
            return sum(1 for v in values if not math.isfinite(v))
        low, high = self.value_range
        return sum(1 for v in values if not low <= v <= high)  # NaN fails both comparisons


_KINDS = frozenset(int(k) for k in FrameType)


def _header_inside(buf: bytearray, start: int, length: int) -> bool | None:
    """Whether a plausible frame header begins inside ``buf[start + 1 : start + length]``.

    ``None``: a sync begins there but its type and count bytes have not arrived yet.
    """
    end = start + length
    j = buf.find(SYNC, start + 1, end)
    while j >= 0:
        if j + 3 >= len(buf):
            return None
        if buf[j + 2] in _KINDS and 1 <= buf[j + 3] <= MAX_VALUES:
            return True
        j = buf.find(SYNC, j + 1, end)
    return False
