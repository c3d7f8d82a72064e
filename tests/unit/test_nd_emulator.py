"""The ND-readout emulator: the bytes it answers, its line timing, DC3/DC1, ESC commands, pty."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from asmcd.clock import VirtualClock
from drivers.emulators.nd_readout import NdReadoutEmulator
from drivers.errors import DriverError
from drivers.nd_protocol import ND_DEFAULT_FRAME, char_time_s
from drivers.serialurl.protocol_ndsim import InProcessLink, get_link

CHAR_S = char_time_s(38400, ND_DEFAULT_FRAME)


class Source:
    """A settable position in metres."""

    def __init__(self, position_m: float = 0.0) -> None:
        self.position_m = position_m

    def __call__(self) -> float:
        return self.position_m


@pytest.fixture
def source() -> Source:
    return Source(0.00523)


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture
def emu(source: Source, clock: VirtualClock) -> Iterator[NdReadoutEmulator]:
    emulator = NdReadoutEmulator(source)
    emulator.open_inprocess(f"emu-{uuid.uuid4().hex[:8]}", clock=clock.now_s)
    yield emulator
    emulator.close()


def link_of(emu: NdReadoutEmulator) -> InProcessLink:
    link = emu.link
    assert link is not None
    return link


def host_read_all(link: InProcessLink) -> bytes:
    return link.host_read(link.host_available())


def exchange(emu: NdReadoutEmulator, request: bytes, clock: VirtualClock) -> bytes:
    """Write ``request`` as the host, service, and read everything once it has arrived."""
    link = link_of(emu)
    link.host_write(request)
    emu.service(clock.now_s())
    clock.advance(1.0)
    return host_read_all(link)


class TestValueReply:
    def test_stx_is_answered_with_the_exact_frame_of_the_source_in_mm(
            self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        assert exchange(emu, b"\x02", clock) == b"+     5.230    \r\n"

    def test_negative_position_and_flags(self, source: Source, clock: VirtualClock) -> None:
        source.position_m = -0.00523
        with NdReadoutEmulator(source, resolution_mm=0.01, sorting="=", series="A") as emu:
            emu.open_inprocess(f"emu-{uuid.uuid4().hex[:8]}", clock=clock.now_s)
            assert exchange(emu, b"\x02", clock) == b"-      5.23  =A\r\n"

    def test_value_is_rounded_to_a_5_um_display_step(self, source: Source,
                                                     clock: VirtualClock) -> None:
        source.position_m = 0.0052312
        with NdReadoutEmulator(source, resolution_mm=0.005) as emu:
            emu.open_inprocess(f"emu-{uuid.uuid4().hex[:8]}", clock=clock.now_s)
            assert exchange(emu, b"\x02", clock) == b"+     5.230    \r\n"

    def test_position_is_latched_when_the_request_is_serviced(
            self, emu: NdReadoutEmulator, source: Source, clock: VirtualClock) -> None:
        link = link_of(emu)
        link.host_write(b"\x02")
        emu.service(0.0)
        source.position_m = 0.1
        clock.advance(1.0)
        assert host_read_all(link) == b"+     5.230    \r\n"
        assert emu.stats()["last_latch_s"] == 0.0

    def test_value_that_cannot_be_displayed_is_sent_as_fault(
            self, emu: NdReadoutEmulator, source: Source, clock: VirtualClock) -> None:
        source.position_m = 1e4
        assert exchange(emu, b"\x02", clock)[12:13] == b"?"


class TestLineTiming:
    def test_reply_is_readable_only_after_request_and_reply_link_time(
            self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        link = link_of(emu)
        link.host_write(b"\x02")
        emu.service(0.0)
        ready_s = 18 * CHAR_S
        clock.sleep_until(ready_s * (1 - 1e-6))
        assert link.host_available() == 0
        clock.sleep_until(ready_s)
        assert link.host_available() == 17

    def test_back_to_back_requests_queue_on_the_line(self, emu: NdReadoutEmulator,
                                                    clock: VirtualClock) -> None:
        link = link_of(emu)
        link.host_write(b"\x02\x02")
        emu.service(0.0)
        clock.sleep_until(18 * CHAR_S)
        assert link.host_available() == 17
        clock.sleep_until(35 * CHAR_S)
        assert link.host_available() == 34

    def test_without_a_clock_replies_are_released_by_a_later_service(self,
                                                                    source: Source) -> None:
        with NdReadoutEmulator(source) as emu:
            emu.open_inprocess(f"emu-{uuid.uuid4().hex[:8]}")
            link = link_of(emu)
            link.host_write(b"\x02")
            emu.service(0.0)
            assert link.host_available() == 0
            emu.service(18 * CHAR_S * 0.99)
            assert link.host_available() == 0
            emu.service(18 * CHAR_S)
            assert link.host_available() == 17


class TestFlowControl:
    def test_dc3_holds_replies_until_dc1(self, emu: NdReadoutEmulator,
                                         clock: VirtualClock) -> None:
        assert exchange(emu, b"\x13\x02", clock) == b""
        assert emu.stats()["held_replies"] == 1
        assert exchange(emu, b"\x11", clock) == b"+     5.230    \r\n"

    def test_replies_beyond_the_100_character_buffer_are_dropped(
            self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        exchange(emu, b"\x13" + b"\x02" * 7, clock)
        assert emu.stats()["dropped_replies"] == 2
        assert len(exchange(emu, b"\x11", clock)) == 5 * 17
        assert link_of(emu).host_available() == 0


class TestCommands:
    def test_identification(self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        assert exchange(emu, b"\x1bA0000\r", clock) == b"\x02ND-281B\r\n"

    def test_error_text_by_esc_and_by_enq(self, emu: NdReadoutEmulator,
                                          clock: VirtualClock) -> None:
        assert exchange(emu, b"\x1bA0301\r", clock) == b"\x02NO ERROR\r\n"
        emu.faults.unit_fault = True
        assert exchange(emu, b"\x05", clock) == b"\x02SIGNAL FAULT\r\n"

    def test_counts_form_has_no_decimal_point(self, emu: NdReadoutEmulator,
                                              clock: VirtualClock) -> None:
        assert exchange(emu, b"\x1bA0200\r", clock) == b"\x02+000005230\r\n"

    def test_counter_reset_zeroes_the_display(self, emu: NdReadoutEmulator, source: Source,
                                              clock: VirtualClock) -> None:
        assert exchange(emu, b"\x1bS0000\r", clock) == b"\x06"
        assert exchange(emu, b"\x02", clock) == b"+     0.000    \r\n"
        source.position_m += 0.001
        assert exchange(emu, b"\x02", clock) == b"+     1.000    \r\n"

    def test_ref_toggle_and_keys_are_acknowledged_unknown_commands_refused(
            self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        assert exchange(emu, b"\x1bF0000\r", clock) == b"\x06"
        assert emu.ref_mode
        assert exchange(emu, b"\x1bT0005\r", clock) == b"\x06"
        assert exchange(emu, b"\x1bZ0000\r", clock) == b"\x15"
        assert exchange(emu, b"\x1bA00000000\r", clock).startswith(b"\x15")

    def test_other_bytes_are_ignored(self, emu: NdReadoutEmulator, clock: VirtualClock) -> None:
        assert exchange(emu, b"xyz\r\n", clock) == b""
        assert emu.stats()["ignored_bytes"] == 5


class TestFaults:
    def test_silent_readout_answers_nothing(self, emu: NdReadoutEmulator,
                                            clock: VirtualClock) -> None:
        emu.faults.silent = True
        assert exchange(emu, b"\x02\x1bA0000\r", clock) == b""

    def test_garbage_is_one_crlf_line_without_inner_lf(self, emu: NdReadoutEmulator,
                                                       clock: VirtualClock) -> None:
        emu.faults.garbage = True
        reply = exchange(emu, b"\x02", clock)
        assert reply.endswith(b"\r\n") and reply.count(b"\n") == 1
        assert reply != b"+     5.230    \r\n"

    def test_truncation_sends_the_first_characters_only(self, emu: NdReadoutEmulator,
                                                        clock: VirtualClock) -> None:
        emu.faults.truncate_to = 9
        assert exchange(emu, b"\x02", clock) == b"+     5.2"

    def test_unit_fault_marks_the_frame_with_question_mark(self, emu: NdReadoutEmulator,
                                                           clock: VirtualClock) -> None:
        emu.faults.unit_fault = True
        assert exchange(emu, b"\x02", clock) == b"+     5.230 ?  \r\n"

    def test_jump_offsets_the_reported_position(self, emu: NdReadoutEmulator,
                                                clock: VirtualClock) -> None:
        emu.faults.jump_m = 0.010
        assert exchange(emu, b"\x02", clock) == b"+    15.230    \r\n"

    def test_corruption_puts_one_nul_before_crlf_repeatably(self, source: Source,
                                                            clock: VirtualClock) -> None:
        replies = []
        for _ in range(2):
            with NdReadoutEmulator(source, seed=7) as emu:
                emu.open_inprocess(f"emu-{uuid.uuid4().hex[:8]}", clock=clock.now_s)
                emu.faults.corrupt = True
                replies.append(exchange(emu, b"\x02", clock))
        assert replies[0] == replies[1]
        assert replies[0].count(b"\x00") == 1 and replies[0].endswith(b"\r\n")

    def test_clear_restores_a_healthy_readout(self, emu: NdReadoutEmulator,
                                              clock: VirtualClock) -> None:
        emu.faults.silent = emu.faults.corrupt = True
        emu.faults.jump_m = 1.0
        emu.faults.clear()
        assert exchange(emu, b"\x02", clock) == b"+     5.230    \r\n"


class TestTransports:
    def test_inprocess_name_is_released_on_close(self, source: Source) -> None:
        name = f"emu-{uuid.uuid4().hex[:8]}"
        emu = NdReadoutEmulator(source)
        assert emu.open_inprocess(name) == f"ndsim://{name}"
        with pytest.raises(DriverError, match="already exists"):
            NdReadoutEmulator(source).open_inprocess(name)
        emu.close()
        emu.close()
        assert get_link(name) is None

    def test_second_transport_is_refused(self, emu: NdReadoutEmulator) -> None:
        with pytest.raises(DriverError, match="already has a transport"):
            emu.open_inprocess("other")

    def test_service_without_transport_is_an_error(self, source: Source) -> None:
        with pytest.raises(DriverError, match="no transport"):
            NdReadoutEmulator(source).service(0.0)

    def test_pty_link_points_at_a_raw_slave_and_is_removed_on_close(
            self, source: Source, tmp_path: Path) -> None:
        link_path = str(tmp_path / "encoder")
        emu = NdReadoutEmulator(source)
        emu.open_pty(link_path)
        assert os.readlink(link_path) == emu.slave_name
        assert emu.slave_name is not None and emu.slave_name.startswith("/dev/pts/")
        emu.close()
        assert not os.path.lexists(link_path)

    def test_pty_refuses_to_replace_a_regular_file(self, source: Source,
                                                   tmp_path: Path) -> None:
        path = tmp_path / "encoder"
        path.write_text("not a link")
        with pytest.raises(DriverError, match="not a symlink"):
            NdReadoutEmulator(source).open_pty(str(path))
        assert path.read_text() == "not a link"

    def test_thread_is_only_for_the_pty(self, emu: NdReadoutEmulator) -> None:
        with pytest.raises(DriverError, match="pty"):
            emu.start()

    def test_resolution_needing_more_than_eight_decimals_is_refused(self,
                                                                   source: Source) -> None:
        with pytest.raises(DriverError, match="decimals"):
            NdReadoutEmulator(source, resolution_mm=1e-9)
