"""Every fault the emulator injects reaches the loop as ok=False with a reason and a counter.

Lock-step at 10 ms with the default timeout (30 ms) and stale limit (65 ms). The
position during a fault must stay the last accepted value: a faulty frame is
never used as position. Clearing the fault brings ok back.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator

import pytest

from asmcd.clock import VirtualClock
from drivers.base import EncoderSample
from drivers.emulators.nd_readout import NdFaults, NdReadoutEmulator
from drivers.heidenhain import HeidenhainNdEncoder

PERIOD_S = 0.010
POSITION_M = 0.010


class Rig:
    def __init__(self, max_speed_m_per_s: float | None = 0.5) -> None:
        self.clock = VirtualClock()
        self.emu = NdReadoutEmulator(lambda: POSITION_M, seed=3)
        url = self.emu.open_inprocess(f"flt-{uuid.uuid4().hex[:8]}", clock=self.clock.now_s)
        self.enc = HeidenhainNdEncoder(url, period_s=PERIOD_S,
                                       max_speed_m_per_s=max_speed_m_per_s)

    def run(self, n: int) -> list[EncoderSample]:
        samples = []
        for _ in range(n):
            now_s = self.clock.now_s()
            samples.append(self.enc.read(now_s))
            self.emu.service(now_s)
            self.clock.sleep_until(now_s + PERIOD_S)
        return samples

    def close(self) -> None:
        self.enc.close()
        self.emu.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def _silent(f: NdFaults) -> None:
    f.silent = True


def _garbage(f: NdFaults) -> None:
    f.garbage = True


def _truncated(f: NdFaults) -> None:
    f.truncate_to = 9


def _unit_fault(f: NdFaults) -> None:
    f.unit_fault = True


def _jump(f: NdFaults) -> None:
    f.jump_m = 0.100


def _corrupt(f: NdFaults) -> None:
    f.corrupt = True


FAULTS: list[tuple[str, Callable[[NdFaults], None], str, str]] = [
    ("silence", _silent, "stale", "timeouts"),
    ("garbage", _garbage, "bad frame", "frames_bad"),
    ("truncated frame", _truncated, "stale", "timeouts"),
    ("fault unit", _unit_fault, "device fault", "frames_fault"),
    ("position jump", _jump, "implausible jump", "frames_rejected"),
    ("corrupted character", _corrupt, "bad frame", "frames_bad"),
]


@pytest.mark.parametrize(("inject", "reason", "counter"), [f[1:] for f in FAULTS],
                         ids=[f[0] for f in FAULTS])
def test_fault_gives_not_ok_with_reason_and_counter_then_recovers(
        rig: Rig, inject: Callable[[NdFaults], None], reason: str, counter: str) -> None:
    healthy = rig.run(5)
    assert healthy[-1].ok
    good_seq = healthy[-1].seq

    inject(rig.emu.faults)
    during = rig.run(12)
    assert not during[-1].ok
    assert reason in during[-1].status, during[-1].status
    assert rig.enc.stats()[counter] > 0
    assert rig.enc.stats()["last_error"]
    for sample in during:
        assert sample.position_m == pytest.approx(POSITION_M, abs=1e-12)
    assert during[-1].seq <= good_seq + 1

    rig.emu.faults.clear()
    after = rig.run(5)
    assert after[-1].ok, after[-1].status
    assert after[-1].seq > during[-1].seq
    assert after[-1].position_m == pytest.approx(POSITION_M, abs=1e-12)


def test_silence_reason_names_the_timeout(rig: Rig) -> None:
    rig.run(3)
    rig.emu.faults.silent = True
    rig.run(10)
    assert "timeout" in rig.enc.stats()["last_error"]


def test_truncation_reason_counts_the_partial_bytes(rig: Rig) -> None:
    rig.run(3)
    rig.emu.faults.truncate_to = 9
    rig.run(10)
    assert "9 bytes of a partial reply" in rig.enc.stats()["last_error"]
    assert rig.enc.stats()["bytes_discarded"] >= 9


def test_single_lost_reply_does_not_make_the_value_stale(rig: Rig) -> None:
    rig.run(5)
    rig.emu.faults.silent = True
    rig.run(1)
    rig.emu.faults.silent = False
    samples = rig.run(8)
    assert rig.enc.stats()["timeouts"] == 1
    assert all(s.ok for s in samples), [s.status for s in samples]


def test_jump_without_speed_limit_passes_as_a_valid_frame() -> None:
    r = Rig(max_speed_m_per_s=None)
    try:
        r.run(3)
        r.emu.faults.jump_m = 0.100
        sample = r.run(3)[-1]
        assert sample.ok and sample.position_m == pytest.approx(POSITION_M + 0.100)
    finally:
        r.close()
