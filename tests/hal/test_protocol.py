"""The framed serial protocol: byte layout, CRC, and a decoder that survives any input."""

from __future__ import annotations

import binascii
import math
import random
import struct

import pytest

from hal.protocol import (
    CRC_TABLE,
    HEADER_LEN,
    MAX_VALUES,
    SEQ_MODULO,
    Frame,
    FrameDecoder,
    FrameType,
    ProtocolError,
    crc16_ccitt_false,
    encode_command,
    encode_sample,
    frame_length,
)


def _garbage(rng: random.Random, n: int) -> bytes:
    """Random bytes that cannot start a frame (no 0xA5), for exact-count tests."""
    return bytes(rng.choice([b for b in range(256) if b != 0xA5]) for _ in range(n))


def _corrupt(frame: bytes, index: int) -> bytes:
    out = bytearray(frame)
    out[index] ^= 0x10
    return bytes(out)


# -- CRC ------------------------------------------------------------------------------
def test_crc_check_value_is_0x29b1() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def test_crc_table_matches_polynomial_0x1021() -> None:
    assert len(CRC_TABLE) == 256
    assert CRC_TABLE[0] == 0 and CRC_TABLE[1] == 0x1021 and CRC_TABLE[0x80] == 0x9188


def test_crc_agrees_with_an_independent_implementation() -> None:
    rng = random.Random(7)
    for n in (0, 1, 2, 21, 300):
        data = rng.randbytes(n)
        assert crc16_ccitt_false(data) == binascii.crc_hqx(data, 0xFFFF)


def test_crc_continues_over_chunks() -> None:
    data = b"arsc-rt sample frame"
    assert crc16_ccitt_false(data[7:], crc16_ccitt_false(data[:7])) == crc16_ccitt_false(data)


# -- layout ---------------------------------------------------------------------------
def test_sample_frame_layout_is_the_documented_one() -> None:
    raw = encode_sample(0x01020304, [1.5, -2.0], ref=7)
    assert len(raw) == frame_length(2) == 22
    assert raw[:2] == b"\xa5\x5a"
    assert raw[2] == 0x01 and raw[3] == 2
    assert raw[4:8] == bytes([4, 3, 2, 1])  # seq, little-endian
    assert struct.unpack_from("<I", raw, 8) == (7,)
    assert struct.unpack_from("<2f", raw, 12) == (1.5, -2.0)
    assert struct.unpack_from("<H", raw, 20) == (crc16_ccitt_false(raw[2:20]),)


def test_command_frame_layout_is_the_documented_one() -> None:
    raw = encode_command(9, [2.5], ref=41)
    assert len(raw) == frame_length(1) == 18
    assert raw[2] == 0x02 and raw[3] == 1
    assert struct.unpack_from("<2sBBIIf", raw) == (b"\xa5\x5a", 2, 1, 9, 41, 2.5)
    assert struct.unpack_from("<H", raw, 16) == (crc16_ccitt_false(raw[2:16]),)


def test_frame_encode_round_trips() -> None:
    frame = Frame(FrameType.SAMPLE, 12, 3, (0.25, 1000.0))
    assert FrameDecoder().feed(frame.encode()) == [frame]


@pytest.mark.parametrize(
    ("values", "seq", "ref"),
    [
        ([], 0, 0),
        ([0.0] * (MAX_VALUES + 1), 0, 0),
        ([1.0], -1, 0),
        ([1.0], SEQ_MODULO, 0),
        ([1.0], 0, SEQ_MODULO),
        ([1e39], 0, 0),
    ],
)
def test_encode_rejects_what_the_format_cannot_carry(values: list[float], seq: int, ref: int) -> None:
    with pytest.raises(ProtocolError):
        encode_sample(seq, values, ref=ref)


# -- decoding -------------------------------------------------------------------------
def test_decoder_reassembles_frames_fed_one_byte_at_a_time() -> None:
    stream = b"".join(encode_sample(k, [k * 0.5, -k]) for k in range(1, 6))
    dec = FrameDecoder()
    frames = [f for i in range(len(stream)) for f in dec.feed(stream[i : i + 1])]
    assert [f.seq for f in frames] == [1, 2, 3, 4, 5]
    assert frames[2].values == (1.5, -3.0)
    assert dec.stats.garbage_bytes == 0 and dec.stats.resyncs == 0


def test_garbage_is_skipped_and_each_recovery_is_one_resync() -> None:
    rng = random.Random(1)
    stream = _garbage(rng, 50) + encode_sample(1, [1.0]) + _garbage(rng, 3) + encode_sample(2, [2.0])
    dec = FrameDecoder()
    assert [f.seq for f in dec.feed(stream)] == [1, 2]
    assert dec.stats.garbage_bytes == 53
    assert dec.stats.resyncs == 2


def test_wrong_crc_is_counted_and_the_neighbours_are_decoded() -> None:
    bad = _corrupt(encode_sample(2, [2.0, 2.0]), 14)
    stream = encode_sample(1, [1.0, 1.0]) + bad + encode_sample(3, [3.0, 3.0])
    dec = FrameDecoder()
    assert [f.seq for f in dec.feed(stream)] == [1, 3]
    assert dec.stats.crc_errors == 1
    assert dec.stats.truncated == 0
    assert dec.stats.lost_frames == 1  # frame 2 never arrived intact


def test_truncated_frame_is_counted_as_truncated_not_as_crc_error() -> None:
    stream = encode_sample(1, [1.0, 1.0]) + encode_sample(2, [2.0, 2.0])[:15] + encode_sample(3, [3.0, 3.0])
    dec = FrameDecoder()
    assert [f.seq for f in dec.feed(stream)] == [1, 3]
    assert dec.stats.truncated == 1
    assert dec.stats.crc_errors == 0


def test_false_sync_with_an_impossible_header_is_skipped() -> None:
    stream = b"\xa5\x5a\x07\x02" + encode_sample(1, [1.0]) + b"\xa5\x5a\x01\x63" + encode_sample(2, [2.0])
    dec = FrameDecoder()
    assert [f.seq for f in dec.feed(stream)] == [1, 2]
    assert dec.stats.crc_errors == 0 and dec.stats.resyncs == 2


def test_out_of_range_and_non_finite_values_are_rejected_but_keep_the_sequence() -> None:
    dec = FrameDecoder(value_range=(-10.0, 10.0))
    stream = b"".join(
        [
            encode_sample(1, [1.0, 1.0]),
            encode_sample(2, [11.0, 1.0]),
            encode_sample(3, [math.nan, 1.0]),
            encode_sample(4, [1.0, -math.inf]),
            encode_sample(5, [-11.0, 12.0]),
            encode_sample(6, [10.0, -10.0]),
        ]
    )
    assert [f.seq for f in dec.feed(stream)] == [1, 6]
    assert dec.stats.rejected_frames == 4
    assert dec.stats.rejected_values == 5
    assert dec.stats.lost_frames == 0


def test_frames_with_the_wrong_value_count_are_rejected() -> None:
    dec = FrameDecoder(n_values=2)
    out = dec.feed(encode_sample(1, [1.0, 2.0]) + encode_sample(2, [1.0, 2.0, 3.0]) + encode_sample(3, [4.0, 5.0]))
    assert [f.seq for f in out] == [1, 3]
    assert dec.stats.wrong_length == 1 and dec.stats.rejected_frames == 1


def test_sequence_gaps_duplicates_and_restarts_are_counted() -> None:
    dec = FrameDecoder()
    seqs = [1, 2, 5, 5, 6, 0, 1]
    out = dec.feed(b"".join(encode_sample(s, [float(s)]) for s in seqs))
    assert [f.seq for f in out] == [1, 2, 5, 6, 0, 1]
    assert dec.stats.lost_frames == 2
    assert dec.stats.duplicates == 1
    assert dec.stats.seq_restarts == 1


def test_sequence_wraps_at_2_to_the_32_without_loss() -> None:
    dec = FrameDecoder()
    out = dec.feed(encode_sample(SEQ_MODULO - 1, [1.0]) + encode_sample(0, [2.0]) + encode_sample(1, [3.0]))
    assert len(out) == 3
    assert dec.stats.lost_frames == 0 and dec.stats.seq_restarts == 0


def test_each_frame_type_has_its_own_sequence() -> None:
    dec = FrameDecoder()
    out = dec.feed(
        encode_sample(1, [1.0]) + encode_command(1, [2.0]) + encode_sample(2, [1.0]) + encode_command(2, [2.0])
    )
    assert [(f.kind, f.seq) for f in out] == [
        (FrameType.SAMPLE, 1),
        (FrameType.COMMAND, 1),
        (FrameType.SAMPLE, 2),
        (FrameType.COMMAND, 2),
    ]
    assert dec.stats.duplicates == 0 and dec.stats.lost_frames == 0


def test_partial_input_waits_and_the_buffer_stays_small() -> None:
    dec = FrameDecoder()
    frame = encode_sample(1, [1.0] * MAX_VALUES)
    assert dec.feed(frame[:-1]) == []
    assert len(dec._buf) == len(frame) - 1
    assert len(dec.feed(frame[-1:])) == 1
    dec.feed(bytes(10_000))  # no sync at all: nothing is kept
    assert len(dec._buf) == 0


def test_reset_buffer_forgets_partial_input_and_optionally_sequences() -> None:
    dec = FrameDecoder()
    dec.feed(encode_sample(1, [1.0]) + encode_sample(2, [1.0])[:9])
    dec.reset_buffer(sequences=True)
    assert [f.seq for f in dec.feed(encode_sample(7, [1.0]))] == [7]
    assert dec.stats.lost_frames == 0 and dec.stats.crc_errors == 0


def test_exact_counts_for_a_mixed_stream() -> None:
    """Every kind of bad input at once: each counted once, every valid frame decoded."""
    rng = random.Random(3)
    stream = bytearray()
    valid: list[int] = []
    expected = {"crc_errors": 0, "truncated": 0, "rejected_frames": 0}
    for seq in range(1, 401):
        frame = encode_sample(seq, [rng.uniform(-100, 100), rng.uniform(0, 1000)])
        kind = rng.choice(["ok", "ok", "ok", "crc", "cut", "range", "junk"])
        if kind == "crc":
            stream += _corrupt(frame, rng.randrange(4, len(frame) - 2))
            expected["crc_errors"] += 1
        elif kind == "cut":
            stream += frame[: rng.randrange(HEADER_LEN, len(frame) - 1)]
            expected["truncated"] += 1
        elif kind == "range":
            stream += encode_sample(seq, [5000.0, 1.0])
            expected["rejected_frames"] += 1
        else:
            stream += frame
            valid.append(seq)
            if kind == "junk":  # after the frame: garbage right after a cut frame is a CRC error
                stream += _garbage(rng, rng.randint(1, 30))
    dec = FrameDecoder(value_range=(-1000.0, 2000.0), n_values=2)
    out = []
    i = 0
    while i < len(stream):
        step = rng.randint(1, 64)
        out += dec.feed(bytes(stream[i : i + step]))
        i += step
    assert [f.seq for f in out] == valid
    assert {k: getattr(dec.stats, k) for k in expected} == expected
    assert dec.stats.lost_frames == expected["crc_errors"] + expected["truncated"]


def test_fuzz_random_bytes_never_raise_and_interleaved_valid_frames_all_decode() -> None:
    """≥ 100 kB of seeded random bytes (sync bytes and plausible headers included)."""
    rng = random.Random(20240501)
    stream = bytearray()
    sent: list[Frame] = []
    garbage_bytes = 0
    seq = 0
    while garbage_bytes < 128 * 1024:
        piece = rng.choice(["random", "sync", "header", "corrupt", "cut"])
        if piece == "random":
            junk = rng.randbytes(rng.randint(1, 400))
        elif piece == "sync":
            junk = b"\xa5\x5a" + rng.randbytes(rng.randint(0, 30))
        elif piece == "header":
            junk = (
                b"\xa5\x5a"
                + bytes([rng.choice([1, 2]), rng.randint(1, MAX_VALUES)])
                + rng.randbytes(rng.randint(0, 80))
            )
        elif piece == "corrupt":
            seq += 1
            junk = _corrupt(encode_sample(seq, [rng.uniform(-1, 1)] * 2), rng.randrange(4, 20))
        else:
            seq += 1
            junk = encode_sample(seq, [rng.uniform(-1, 1)] * 2)[: rng.randrange(1, 21)]
        stream += junk
        garbage_bytes += len(junk)
        seq += 1
        frame = Frame(
            FrameType.SAMPLE,
            seq,
            0,
            tuple(struct.unpack("<2f", struct.pack("<2f", rng.uniform(-500, 500), rng.uniform(0, 1000)))),
        )
        stream += frame.encode()
        sent.append(frame)
    dec = FrameDecoder(value_range=(-1e6, 1e6), n_values=2)
    got: list[Frame] = []
    i = 0
    while i < len(stream):
        step = rng.randint(1, 512)
        got += dec.feed(bytes(stream[i : i + step]))
        i += step
    assert garbage_bytes >= 100 * 1024
    assert [f for f in got if f in sent] == sent  # every valid frame, in order
    assert len(got) == len(sent)  # and nothing made up from the garbage
    assert dec.stats.crc_errors + dec.stats.truncated > 0
    assert dec.stats.resyncs > 0
    assert dec.stats.garbage_bytes <= dec.stats.bytes_in


def test_fuzz_pure_noise_and_bit_flips_never_raise() -> None:
    rng = random.Random(99)
    dec = FrameDecoder(value_range=(-10.0, 10.0), n_values=2)
    for _ in range(200):
        dec.feed(rng.randbytes(rng.randint(0, 1024)))
    clean = [encode_sample(k, [rng.uniform(-5, 5), rng.uniform(-5, 5)]) for k in range(1, 2001)]
    flipped = bytearray(b"".join(clean))
    hit_frames = set()
    for _ in range(300):
        pos = rng.randrange(len(flipped))
        flipped[pos] ^= 1 << rng.randrange(8)
        hit_frames.add(pos // 22)
    dec = FrameDecoder(value_range=(-10.0, 10.0), n_values=2)
    out = dec.feed(bytes(flipped))
    # CRC-16 catches every 1-3 bit error in a frame: nothing corrupted gets through.
    assert {f.seq for f in out} == {k + 1 for k in range(len(clean)) if k not in hit_frames}
