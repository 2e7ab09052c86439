"""FrameDecoder throughput on a SAMPLE stream, against the bare cobs.decode + struct.unpack cost.

Prints one JSON line. The ratio (decoder / baseline frames per second) shows what the framing, CRC,
validation and message construction add on top of the unavoidable work; absolute numbers depend on the
machine, so the ratio is the figure to compare across runs.
"""

from __future__ import annotations

import json
import struct
import time

from cobs import cobs
from magrehab.drivers import protocol

N_FRAMES = 100_000
CHUNK_BYTES = 4096  # roughly what one serial read returns at 1 Mbaud
REPEATS = 5


def _stream() -> bytes:
    return b"".join(protocol.encode(protocol.Sample(
        device_time_us=1000 * i, seq=i, encoder_counts=i - 50_000, laser_range_mm=385, laser_status=0,
        laser_seq=i // 30 % 256, interrupters=0b00100, motor_force_n=1.5, flags=protocol.FLAG_MOTOR_ENABLED,
        command_seq=i)) for i in range(N_FRAMES))


def _decoder(chunks: list[bytes]) -> int:
    dec, n = protocol.FrameDecoder(), 0
    for chunk in chunks:
        n += len(dec.feed(chunk))
    return n


def _baseline(stream: bytes) -> int:
    unpack = struct.Struct("<BBQIiHBBBfHIH").unpack
    n = 0
    for frame in stream.split(b"\x00")[:-1]:
        unpack(cobs.decode(frame))
        n += 1
    return n


def _best_rate_fps(fn, arg) -> float:
    best_s = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        n = fn(arg)
        best_s = min(best_s, time.perf_counter() - t0)
    assert n == N_FRAMES
    return N_FRAMES / best_s


def main() -> None:
    stream = _stream()
    chunks = [stream[i:i + CHUNK_BYTES] for i in range(0, len(stream), CHUNK_BYTES)]
    decoder_fps = _best_rate_fps(_decoder, chunks)
    baseline_fps = _best_rate_fps(_baseline, stream)
    print(json.dumps({
        "benchmark": "protocol_decode", "frames": N_FRAMES, "frame_bytes": len(stream) // N_FRAMES,
        "decoder_frames_per_s": round(decoder_fps), "baseline_frames_per_s": round(baseline_fps),
        "ratio_decoder_to_baseline": round(decoder_fps / baseline_fps, 3),
    }))


if __name__ == "__main__":
    main()
