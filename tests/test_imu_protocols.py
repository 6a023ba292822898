"""Protocol decoders: round trips, checksums, mounting, and a fuzz of ≥ 100 000 noisy bytes per protocol."""

from __future__ import annotations

import functools
import math
import operator
import struct

import numpy as np
import pytest

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from imu.mounting import mounting_matrix
from imu.protocols import PROTOCOL_NAMES, ImuSample, make_decoder
from imu.protocols.csvline import CsvLineDecoder, encode_csvline
from imu.protocols.vectornav import VectorNavDecoder, crc16_ccitt, encode_vnimu, encode_vnymr, frame_message
from imu.protocols.witmotion import (
    WitMotionDecoder,
    encode_accel,
    encode_angle,
    encode_gyro,
    encode_time,
    frame,
)

FUZZ_GARBAGE_BYTES = 100_000
"""Random / corrupted bytes per protocol in the fuzz test (the issue's minimum)."""
FUZZ_MAX_SPURIOUS_FRACTION = 0.01
"""Samples decoded from noise alone, as a fraction of the valid frames (checksums make it ~0)."""


def _feed_chunked(decoder: object, data: bytes, rng: np.random.Generator) -> list[ImuSample]:
    out: list[ImuSample] = []
    i = 0
    while i < len(data):
        n = int(rng.integers(1, 700))
        out.extend(decoder.feed(data[i : i + n]))  # type: ignore[attr-defined]
        i += n
    return out


def _is_subsequence(wanted: list[ImuSample], got: list[ImuSample]) -> bool:
    it = iter(got)
    return all(any(w == g for g in it) for w in wanted)


# --- checksums and round trips ------------------------------------------------------------------------------


def test_crc16_matches_the_xmodem_check_value() -> None:
    assert crc16_ccitt(b"123456789") == 0x31C3  # CRC-16/XMODEM (= VectorNav CRC16-CCITT) check value


def _crc16_vectornav_reference(body: bytes) -> int:
    """The byte-wise CRC of the VectorNav user manual (shift/xor form of poly 0x1021, init 0)."""
    crc = 0
    for b in body:
        crc = ((crc >> 8) | (crc << 8)) & 0xFFFF
        crc ^= b
        crc ^= (crc & 0xFF) >> 4
        crc ^= (crc << 12) & 0xFFFF
        crc ^= ((crc & 0xFF) << 5) & 0xFFFF
    return crc


def test_crc16_matches_the_vectornav_reference_on_random_bodies() -> None:
    rng = np.random.default_rng(5)
    for n in [0, 1, 2, *rng.integers(3, 300, 500).tolist()]:
        body = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16_ccitt(body) == _crc16_vectornav_reference(body)


def test_csvline_round_trip_and_checksum() -> None:
    line = encode_csvline(123456, (0.1, -0.2, 0.003), (0.5, 0.0, -9.80665), 31.5)
    body, ck = line.rstrip(b"\n").split(b"*")
    assert int(ck, 16) == functools.reduce(operator.xor, body, 0)
    dec = CsvLineDecoder()
    (s,) = dec.feed(line)
    assert s == ImuSample(0.123456, (0.1, -0.2, 0.003), (0.5, 0.0, -9.80665), 31.5)
    # Without checksum, with CRLF, with a comment line and garbage lines.
    out = dec.feed(b"# boot banner\r\n200000,1,2,3,4,5,6\r\nnot,a,frame\n\xff\xfe\n" + line[:-4] + b"*00\n")
    assert [x.gyro_rad_s for x in out] == [(1.0, 2.0, 3.0)]
    assert dec.counters["skipped_messages"] == 1
    assert dec.counters["unchecked_frames"] == 1
    assert dec.counters["checksum_errors"] == 1
    assert dec.counters["parse_errors"] == 1
    strict = CsvLineDecoder(require_checksum=True)
    assert strict.feed(b"1,1,2,3,4,5,6\n") == []


def test_csvline_unwraps_32_bit_micros_and_counts_resets() -> None:
    dec = CsvLineDecoder()
    wrap = 1 << 32
    times = [wrap - 2000, wrap - 1000, 0, 1000]  # micros() wraps after 71.6 min
    out = dec.feed(b"".join(encode_csvline(t, (0, 0, 0), (0, 0, -9.8)) for t in times))
    assert np.allclose(np.diff([s.t_s for s in out]), 1e-3)
    out2 = dec.feed(encode_csvline(5, (0, 0, 0), (0, 0, -9.8)))  # board reset: clock restarts
    assert out2[0].t_s == pytest.approx(5e-6)
    assert dec.counters["time_resets"] == 1


def test_vectornav_messages_checksums_and_skips() -> None:
    dec = VectorNavDecoder()
    imu_xor = encode_vnimu((0.2, 0.0, 0.45), (0.1, -0.2, -9.807), (0.001, -0.002, 0.003), 24.5, 101.3)
    ymr_crc = encode_vnymr((10.0, -3.0, 1.5), (0.2, 0.0, 0.45), (0.0, 0.1, -9.8), (0.01, 0.0, -0.02), "crc16")
    body = imu_xor[1 : imu_xor.index(b"*")]
    assert int(imu_xor[imu_xor.index(b"*") + 1 : -2], 16) == functools.reduce(operator.xor, body, 0)
    stream = (
        b"$VNERR,03*72\r\n"
        + frame_message(b"VNRRG,06,14", "xor")
        + frame_message(b"VNQMR,0,0,0,1", "xor")
        + imu_xor
        + ymr_crc
        + imu_xor.replace(b"24.5", b"24.6")  # payload changed, checksum stale
        + frame_message(b"VNIMU,1,2,3,4,5,6,7,8,9,10,11", "none")
    )
    out = dec.feed(stream)
    assert [s.gyro_rad_s for s in out] == [(0.001, -0.002, 0.003), (0.01, 0.0, -0.02)]
    assert out[0].accel_m_s2 == (0.1, -0.2, -9.807) and out[0].temp_c == 24.5 and out[0].t_s is None
    assert dec.last_ypr_deg == (10.0, -3.0, 1.5)
    c = dec.counters
    assert c["skipped_messages"] == 2 and c["unsupported_messages"] == 1 and c["checksum_errors"] == 2
    loose = VectorNavDecoder(require_checksum=False)
    assert len(loose.feed(frame_message(b"VNIMU,1,2,3,4,5,6,7,8,9,10,11", "none"))) == 1
    assert loose.counters["unchecked_frames"] == 1


def test_witmotion_frames_scaling_and_time() -> None:
    dec = WitMotionDecoder(mounting="frd")
    t = 1_765_500_000.25
    data = encode_time(t) + encode_accel((0.0, 0.0, GRAVITY_M_S2), 26.5) + encode_gyro((0.1, -0.2, 0.3)) + encode_angle(
        (1.0, 2.0, 3.0))
    (s,) = dec.feed(data)
    assert s.t_s == pytest.approx(t, abs=1e-3)
    assert s.accel_m_s2[2] == pytest.approx(GRAVITY_M_S2, abs=16 * GRAVITY_M_S2 / 32768)
    assert s.gyro_rad_s == pytest.approx((0.1, -0.2, 0.3), abs=math.radians(2000 / 32768))
    assert s.temp_c == 26.5
    assert dec.last_rpy_deg == pytest.approx((1.0, 2.0, 3.0), abs=180 / 32768)
    # Hand-built frame: raw int16 codes and the sum checksum.
    raw = struct.pack("<hhhh", 16384, -16384, 0, 2500)
    f = bytes((0x55, 0x51)) + raw
    f += bytes((sum(f) & 0xFF,))
    assert f == frame(0x51, raw)
    # Default mounting FLU: module z up → body z down.
    (s2,) = WitMotionDecoder().feed(encode_accel((1.0, 2.0, GRAVITY_M_S2)) + encode_gyro((0.1, 0.2, 0.3)))
    assert s2.accel_m_s2 == pytest.approx((1.0, -2.0, -GRAVITY_M_S2), abs=5e-3)
    assert s2.gyro_rad_s == pytest.approx((0.1, -0.2, -0.3), abs=1e-3)


def test_witmotion_resyncs_one_byte_after_a_bad_checksum() -> None:
    good = encode_accel((0.0, 0.0, 9.8)) + encode_gyro((0.0, 0.0, 0.1))
    # A false header: 0x55 0x51 followed by the start of a real frame (0x55 in the data of the false one).
    # Jumping 11 bytes after the failed checksum would lose the real frames; advancing one byte does not.
    data = b"\x55\x51\x00" + good
    dec = WitMotionDecoder(mounting="frd")
    assert len(dec.feed(data)) == 1
    assert dec.counters["checksum_errors"] >= 1
    assert dec.counters["garbage_bytes"] == 3


def test_mounting_specs() -> None:
    assert np.array_equal(mounting_matrix("frd"), np.eye(3))
    assert np.array_equal(mounting_matrix("flu"), np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(mounting_matrix("euler:180,0,0"), np.diag([1.0, -1.0, -1.0]))
    rfu = mounting_matrix("rfu")
    assert np.allclose(rfu @ [0, 1, 0], [1, 0, 0])  # sensor y (forward) → body x
    assert np.allclose(mounting_matrix("matrix:0,1,0,1,0,0,0,0,-1"), rfu)
    for bad in ("fru", "euler:1,2", "matrix:1,0,0,0,1,0,0,0,-1", "matrix:2,0,0,0,1,0,0,0,1", "euler:a,b,c"):
        with pytest.raises(RigInputError, match="mounting"):
            mounting_matrix(bad)
    with pytest.raises(RigInputError, match="unknown IMU protocol"):
        make_decoder("nmea")


# --- fuzz ----------------------------------------------------------------------------------------------------


def _valid_frames(protocol: str, n: int, rng: np.random.Generator) -> list[tuple[bytes, ImuSample]]:
    """n valid frames and the sample each must decode to (values on the wire's grid, mounting frd)."""
    out: list[tuple[bytes, ImuSample]] = []
    for k in range(n):
        if protocol == "csvline":
            g = tuple(float(v) for v in rng.integers(-5000, 5000, 3) / 1000.0)
            a = tuple(float(v) for v in rng.integers(-20000, 20000, 3) / 1000.0)
            t_us = 1000 * (k + 1)
            data = b"\n" + encode_csvline(t_us, g, a, 25.0)  # a line protocol: frames start a line
            out.append((data, ImuSample(t_us * 1e-6, g, a, 25.0)))  # type: ignore[arg-type]
        elif protocol == "vectornav":
            g = tuple(float(v) for v in rng.integers(-5000, 5000, 3) / 1e6)
            a = tuple(float(v) for v in rng.integers(-20000, 20000, 3) / 1000.0)
            ck = "crc16" if k % 2 else "xor"
            if k % 3:
                data = encode_vnimu((0.2, 0.0, 0.45), a, g, 25.0, 101.325, ck)
                out.append((data, ImuSample(None, g, a, 25.0)))  # type: ignore[arg-type]
            else:
                data = encode_vnymr((1.0, 2.0, 3.0), (0.2, 0.0, 0.45), a, g, ck)
                out.append((data, ImuSample(None, g, a, None)))  # type: ignore[arg-type]
        else:
            ga = rng.integers(-32768, 32768, 6)
            acc_scale = 16.0 * GRAVITY_M_S2 / 32768.0
            gyr_scale = math.radians(2000.0) / 32768.0
            t = 1_765_000_000.0 + k * 0.01
            data = (encode_time(t) + frame(0x51, struct.pack("<hhhh", *ga[:3], 2500))
                    + frame(0x52, struct.pack("<hhhh", *ga[3:], 330)) + encode_angle((0.0, 0.0, 0.0)))
            expected = ImuSample(
                round(t * 1000) / 1000.0,
                tuple(float(v) * gyr_scale for v in ga[3:]),  # type: ignore[arg-type]
                tuple(float(v) * acc_scale for v in ga[:3]),  # type: ignore[arg-type]
                25.0,
            )
            out.append((data, expected))
    return out


def _noise(rng: np.random.Generator, protocol: str, frames: list[tuple[bytes, ImuSample]]) -> bytes:
    """Random bytes, protocol-flavoured junk, truncated frames and frames with a flipped bit."""
    kind = int(rng.integers(5))
    if kind == 0:
        return rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8).tobytes()
    if kind == 1:  # printable junk with the protocol's delimiters
        alphabet = np.frombuffer(b"0123456789,.-+*$VNIMUYRX\r\n\x55\x51\x52\x50", dtype=np.uint8)
        return alphabet[rng.integers(0, alphabet.size, int(rng.integers(1, 120)))].tobytes()
    data = frames[int(rng.integers(len(frames)))][0]
    if kind == 2:  # truncated frame
        return data[: int(rng.integers(1, len(data)))]
    b = bytearray(data)  # corrupted frame: one flipped bit (a checksum must reject it)
    b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    if protocol == "csvline" and kind == 3:
        b += b"\n"
    return bytes(b)


@pytest.mark.parametrize("protocol", PROTOCOL_NAMES)
def test_fuzz_noise_never_crashes_and_every_valid_frame_is_recovered(protocol: str) -> None:
    rng = np.random.default_rng({"csvline": 1, "vectornav": 2, "witmotion": 3}[protocol])
    frames = _valid_frames(protocol, 2500, rng)
    chunks: list[bytes] = []
    noise_bytes = 0
    for data, _ in frames:
        while True:
            junk = _noise(rng, protocol, frames)
            chunks.append(junk)
            noise_bytes += len(junk)
            if rng.random() < 0.5:
                break
        chunks.append(data)
    while noise_bytes < FUZZ_GARBAGE_BYTES:
        junk = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
        chunks.append(junk)
        noise_bytes += len(junk)
    stream = b"".join(chunks)
    assert noise_bytes >= FUZZ_GARBAGE_BYTES

    decoder = make_decoder(protocol, "frd")
    got = _feed_chunked(decoder, stream, rng)
    wanted = [s for _, s in frames]
    assert _is_subsequence(wanted, got), f"{protocol}: a valid frame was lost"
    c = decoder.counters
    # Noise contains truncated and bit-flipped copies of valid frames; intact parts of them decode again (a
    # WitMotion group with a broken time frame still has good accel + gyro frames) and are not spurious.
    # Spurious = values that were never sent. Truncated csvline lines cut before "*XX" are well-formed
    # *unchecked* lines (the checksum is optional) and are allowed for; checked frames must be ~ all real.
    sent = {(s.gyro_rad_s, s.accel_m_s2) for s in wanted}
    spurious = sum((s.gyro_rad_s, s.accel_m_s2) not in sent for s in got)
    print(f"\nfuzz {protocol}: {len(stream)} bytes ({noise_bytes} noise), {len(wanted)} valid frames all recovered, "
          f"{spurious} samples with values never sent, counters {c}")
    assert spurious <= c["unchecked_frames"] + FUZZ_MAX_SPURIOUS_FRACTION * len(wanted)
    assert c["garbage_bytes"] > 0 and c["checksum_errors"] > 0
    if protocol == "csvline":
        strict = CsvLineDecoder("frd", require_checksum=True)
        got_strict = _feed_chunked(strict, stream, rng)
        assert _is_subsequence(wanted, got_strict)
        strict_spurious = sum((s.gyro_rad_s, s.accel_m_s2) not in sent for s in got_strict)
        assert strict_spurious <= FUZZ_MAX_SPURIOUS_FRACTION * len(wanted)


@pytest.mark.parametrize("protocol", PROTOCOL_NAMES)
def test_pure_random_bytes_decode_to_almost_nothing(protocol: str) -> None:
    rng = np.random.default_rng(99)
    decoder = make_decoder(protocol)
    got = _feed_chunked(decoder, rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes(), rng)
    assert len(got) <= 2
    assert decoder.counters["garbage_bytes"] > 190_000
