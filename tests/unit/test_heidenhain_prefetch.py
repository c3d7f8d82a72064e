"""Requests on cue: the value read at a deadline was latched a short lead before it."""

from __future__ import annotations

from drivers.emulators.nd_readout import NdReadoutEmulator
from drivers.heidenhain import HeidenhainNdEncoder
from drivers.nd_protocol import CharFrame, char_time_s


def test_on_cue_requests_replace_pipelining() -> None:
    t = {"now": 0.0}
    position = {"m": 0.1}
    emulator = NdReadoutEmulator(lambda: position["m"])
    url = emulator.open_inprocess("prefetch-test", clock=lambda: t["now"])
    encoder = HeidenhainNdEncoder(url)
    try:
        assert encoder.prefetch(0.075)           # request 25 ms before the deadline at 0.1
        emulator.service(0.075)
        position["m"] = 0.2                     # the rod moves after the latch
        t["now"] = 0.1
        sample = encoder.read(0.1)
        assert sample.ok and sample.position_m == 0.1
        expected = 0.075 + char_time_s(38400, CharFrame(7, "E", 2))
        assert abs(sample.stamp_s - expected) < 1e-12
        requests = encoder.stats()["requests"]
        t["now"] = 0.2
        encoder.read(0.2)                       # on cue: read() alone sends nothing
        assert encoder.stats()["requests"] == requests
    finally:
        encoder.close()
        emulator.close()
