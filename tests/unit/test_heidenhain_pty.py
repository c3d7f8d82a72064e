"""The driver on a real pseudo-terminal: tty semantics between the driver and the emulator.

No sleeps: waits are select() on the file descriptors with a bounded deadline.
"""

from __future__ import annotations

import select
import termios
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drivers.base import EncoderSample
from drivers.emulators.nd_readout import NdReadoutEmulator
from drivers.heidenhain import HeidenhainNdEncoder
from drivers.nd_protocol import ND_DEFAULT_FRAME, char_time_s

POSITION_M = 0.123456
CHAR_S = char_time_s(38400, ND_DEFAULT_FRAME)
DEADLINE_S = 5.0


def wait_readable(fd: int, enough: Callable[[], bool], what: str) -> None:
    """select() on ``fd`` until ``enough()`` holds, for at most DEADLINE_S."""
    deadline = time.monotonic() + DEADLINE_S
    while not enough():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            pytest.fail(f"timed out waiting for {what}")
        select.select([fd], [], [], remaining)


def service_until_requests(emu: NdReadoutEmulator, t_s: float, n: int) -> None:
    """Service the emulator at ``t_s`` until it has seen ``n`` requests in total."""
    master = emu.fileno()
    assert master is not None

    def seen() -> bool:
        emu.service(t_s)
        return bool(emu.stats()["requests"] >= n)

    wait_readable(master, seen, f"request {n}")


@pytest.fixture
def emu(tmp_path: Path) -> Iterator[NdReadoutEmulator]:
    emulator = NdReadoutEmulator(lambda: POSITION_M)
    emulator.open_pty(str(tmp_path / "asmcd-encoder"))
    yield emulator
    emulator.close()


def test_lockstep_times_over_a_real_pty(emu: NdReadoutEmulator, tmp_path: Path) -> None:
    with HeidenhainNdEncoder(str(tmp_path / "asmcd-encoder")) as enc:
        fd = enc.port.fileno()
        samples: list[EncoderSample] = []
        for k in range(6):
            t_s = k * 0.010
            emu.service(t_s)
            if k:
                wait_readable(fd, lambda: enc.port.in_waiting >= 17, "the reply")
            samples.append(enc.read(t_s))
            service_until_requests(emu, t_s, k + 1)
        assert not samples[0].ok
        for k, sample in enumerate(samples[1:], start=1):
            assert sample.ok, sample.status
            assert sample.seq == k - 1
            assert sample.position_m == pytest.approx(POSITION_M, abs=0.6e-6)
            assert sample.stamp_s == pytest.approx((k - 1) * 0.010 + CHAR_S)


def test_emulator_thread_serves_a_driver_polled_in_real_time(emu: NdReadoutEmulator,
                                                            tmp_path: Path) -> None:
    emu.start()
    with HeidenhainNdEncoder(str(tmp_path / "asmcd-encoder")) as enc:
        fd = enc.port.fileno()
        deadline = time.monotonic() + DEADLINE_S
        sample = enc.read(time.monotonic())
        while sample.seq < 5:
            now_s = time.monotonic()
            if now_s > deadline:
                pytest.fail(f"only {sample.seq + 1} values in {DEADLINE_S} s: {enc.stats()}")
            select.select([fd], [], [], 0.05)
            sample = enc.read(time.monotonic())
        assert sample.ok and sample.position_m == pytest.approx(POSITION_M, abs=0.6e-6)
        assert sample.stamp_s <= time.monotonic()
        assert enc.stats()["frames_bad"] == 0
    emu.stop()
    assert emu.stats()["thread_error"] is None


def test_kernel_parity_check_is_enabled_on_a_tty(emu: NdReadoutEmulator,
                                                 tmp_path: Path) -> None:
    with HeidenhainNdEncoder(str(tmp_path / "asmcd-encoder")) as enc:
        iflag = termios.tcgetattr(enc.port.fileno())[0]
        assert enc.stats()["parity_check"]
        assert iflag & termios.INPCK and not iflag & (termios.IGNPAR | termios.PARMRK)
    with HeidenhainNdEncoder(str(tmp_path / "asmcd-encoder"), bytesize=8, parity="N") as enc:
        assert not enc.stats()["parity_check"]


def test_spy_url_wraps_the_pty_and_logs_the_traffic(emu: NdReadoutEmulator,
                                                    tmp_path: Path) -> None:
    dump = tmp_path / "spy.txt"
    with HeidenhainNdEncoder(f"spy://{tmp_path / 'asmcd-encoder'}?file={dump}") as enc:
        enc.read(0.0)
        service_until_requests(emu, 0.0, 1)
        emu.service(0.01)
        wait_readable(enc.port.fileno(), lambda: enc.port.in_waiting >= 17, "the reply")
        assert enc.read(0.01).ok
    assert "TX" in dump.read_text() or "RX" in dump.read_text()


def test_emulator_gone_is_reported_not_raised(tmp_path: Path) -> None:
    emulator = NdReadoutEmulator(lambda: POSITION_M)
    emulator.open_pty(str(tmp_path / "asmcd-encoder"))
    with HeidenhainNdEncoder(str(tmp_path / "asmcd-encoder"), request_timeout_s=0.02,
                             stale_limit_s=0.05) as enc:
        emulator.close()
        samples = [enc.read(k * 0.01) for k in range(10)]
        assert not samples[-1].ok and "error" in samples[-1].status
        assert enc.stats()["io_errors"] > 0
