"""Coverage-guided fuzzing of the decoders with atheris (libFuzzer), optional: ``pip install atheris``.

Run by tests/fuzz/test_fuzz_decoders.py for a bounded number of runs when atheris is installed; run it by hand
for longer, e.g. ``python tests/fuzz/fuzz_atheris_harness.py -max_total_time=600 -max_len=512`` (libFuzzer flags;
a crashing input is written to ./crash-*). The first input byte picks the mode: even = raw serial stream,
odd = the rest is a packet whose CRC is recomputed before framing (so the checks behind the CRC are reached);
every input is also fed to every bus-message decoder.
"""

import binascii
import struct
import sys

import atheris

with atheris.instrument_imports():
    from cobs import cobs
    from magrehab.contracts import messages as m
    from magrehab.drivers import protocol as p


def one_input(data: bytes) -> None:
    if not data:
        return
    mode, rest = data[0], data[1:]
    if mode & 1 and len(rest) >= 2:
        packet = rest[:-2] + struct.pack("<H", binascii.crc_hqx(rest[:-2], 0xFFFF))
        stream = b"\x00" + cobs.encode(packet) + b"\x00"
    else:
        stream = rest
    dec = p.FrameDecoder()
    chunk = 1 + (mode >> 1)
    n_out = 0
    for i in range(0, len(stream), chunk):
        n_out += len(dec.feed(stream[i:i + chunk]))
        assert len(dec._buf) <= p.MAX_FRAME_LEN
    s = dec.stats
    assert n_out == s.frames_ok
    for t in m.MESSAGE_TYPES:
        r = m.decode(rest, t)
        assert r is None or type(r) is t
    r = m.decode_any(rest)
    assert r is None or type(r) in m.MESSAGE_TYPES


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
