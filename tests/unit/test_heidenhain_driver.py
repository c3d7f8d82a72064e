"""HeidenhainNdEncoder against the emulator in lock-step, against a scripted device, via loop://."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from typing import Any

import pytest

from asmcd.clock import VirtualClock
from drivers.base import encoder_class
from drivers.emulators.nd_readout import NdReadoutEmulator
from drivers.errors import DriverConfigError, DriverError
from drivers.heidenhain import HeidenhainNdEncoder
from drivers.nd_protocol import ND_DEFAULT_FRAME, char_time_s, format_reply
from drivers.serialurl import InProcessLink, create_link

PERIOD_S = 0.010
CHAR_S = char_time_s(38400, ND_DEFAULT_FRAME)


class Ramp:
    """Position in metres as a function of the virtual clock: x = x0 + v t."""

    def __init__(self, clock: VirtualClock, x0_m: float = 0.010, v_m_per_s: float = 0.05) -> None:
        self.clock, self.x0_m, self.v_m_per_s = clock, x0_m, v_m_per_s

    def at(self, t_s: float) -> float:
        return self.x0_m + self.v_m_per_s * t_s

    def __call__(self) -> float:
        return self.at(self.clock.now_s())


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture
def rig(clock: VirtualClock) -> Iterator[tuple[NdReadoutEmulator, str, Ramp]]:
    ramp = Ramp(clock)
    emu = NdReadoutEmulator(ramp)
    url = emu.open_inprocess(f"enc-{uuid.uuid4().hex[:8]}", clock=clock.now_s)
    yield emu, url, ramp
    emu.close()


@pytest.fixture
def device() -> Iterator[InProcessLink]:
    """A bare link the test drives as the device, byte by byte."""
    link = create_link(f"dev-{uuid.uuid4().hex[:8]}")
    yield link
    link.close()


def cycle(enc: HeidenhainNdEncoder, emu: NdReadoutEmulator, clock: VirtualClock,
          period_s: float = PERIOD_S) -> Any:
    """One loop period as the simulated rig runs it: read, service the emulator, advance."""
    now_s = clock.now_s()
    sample = enc.read(now_s)
    emu.service(now_s)
    clock.sleep_until(now_s + period_s)
    return sample


class TestLockStep:
    def test_value_requested_at_k_arrives_at_k_plus_1_stamped_at_the_latch(
            self, rig: tuple[NdReadoutEmulator, str, Ramp], clock: VirtualClock) -> None:
        emu, url, ramp = rig
        with HeidenhainNdEncoder(url, period_s=PERIOD_S) as enc:
            first = cycle(enc, emu, clock)
            assert not first.ok and first.seq == -1 and math.isnan(first.position_m)
            for k in range(1, 20):
                sample = cycle(enc, emu, clock)
                t_request_s = (k - 1) * PERIOD_S
                assert sample.ok, sample.status
                assert sample.seq == k - 1
                assert sample.stamp_s == pytest.approx(t_request_s + CHAR_S, abs=1e-12)
                assert sample.position_m == pytest.approx(ramp.at(t_request_s), abs=0.6e-6)
            assert enc.stats()["frames_good"] == 19
            assert enc.stats()["requests"] == 20

    def test_scale_sign_and_offset_map_readout_mm_to_rig_metres(
            self, rig: tuple[NdReadoutEmulator, str, Ramp], clock: VirtualClock) -> None:
        emu, url, ramp = rig
        ramp.v_m_per_s = 0.0
        with HeidenhainNdEncoder(url, scale_m_per_unit=2e-3, sign=-1, offset_m=0.5) as enc:
            cycle(enc, emu, clock)
            sample = cycle(enc, emu, clock)
        assert sample.position_m == pytest.approx(0.5 - 2e-3 * 10.0)

    def test_period_shorter_than_the_link_gets_a_value_every_other_cycle(
            self, rig: tuple[NdReadoutEmulator, str, Ramp], clock: VirtualClock) -> None:
        emu, url, _ = rig
        with HeidenhainNdEncoder(url) as enc:
            seqs = [cycle(enc, emu, clock, period_s=0.004).seq for _ in range(9)]
            assert enc.stats()["requests"] == 5
            assert enc.stats()["timeouts"] == 0
        assert seqs == [-1, -1, 0, 0, 1, 1, 2, 2, 3]

    def test_period_equal_to_the_link_time_still_gets_a_value_every_cycle(
            self, rig: tuple[NdReadoutEmulator, str, Ramp], clock: VirtualClock) -> None:
        emu, url, _ = rig
        with HeidenhainNdEncoder(url) as enc:
            period_s = enc.min_period_s()
            enc.check_period(period_s)
            seqs = [cycle(enc, emu, clock, period_s=period_s).seq for _ in range(50)]
        assert seqs == list(range(-1, 49))

    def test_unchanged_sample_is_the_same_object(self, rig: tuple[NdReadoutEmulator, str, Ramp],
                                                 clock: VirtualClock) -> None:
        emu, url, _ = rig
        with HeidenhainNdEncoder(url) as enc:
            cycle(enc, emu, clock)
            a = enc.read(clock.now_s())
            b = enc.read(clock.now_s())
        assert a is b and a.ok


class TestScriptedDevice:
    def open(self, link: InProcessLink, **kwargs: Any) -> HeidenhainNdEncoder:
        return HeidenhainNdEncoder(link.url, **kwargs)

    def test_partial_reply_waits_without_a_new_request(self, device: InProcessLink) -> None:
        with self.open(device) as enc:
            enc.read(0.0)
            assert device.device_read() == b"\x02"
            device.device_write(b"-      5.23")
            assert enc.read(0.005).seq == -1
            assert device.device_read() == b""
            device.device_write(b"  =A\r\n")
            sample = enc.read(0.010)
            assert sample.ok and sample.position_m == pytest.approx(-5.23e-3)
            assert sample.stamp_s == pytest.approx(CHAR_S)
            assert device.device_read() == b"\x02"

    def test_inch_frame_is_rejected_by_default(self, device: InProcessLink) -> None:
        with self.open(device) as enc:
            enc.read(0.0)
            device.device_write(b'+    1.0000 "  \r\n')
            sample = enc.read(0.01)
            assert not sample.ok and "inch" in sample.status
            assert enc.stats()["frames_rejected"] == 1

    def test_inch_frame_is_converted_when_configured(self, device: InProcessLink) -> None:
        with self.open(device, inch="convert") as enc:
            enc.read(0.0)
            device.device_write(b'+    1.0000 "  \r\n')
            sample = enc.read(0.01)
            assert sample.ok and sample.position_m == pytest.approx(0.0254)

    def test_unsolicited_frame_is_bad_and_resyncs_for_one_read(
            self, device: InProcessLink) -> None:
        with self.open(device) as enc:
            enc.read(0.0)
            device.device_write(format_reply(1.0, 3))
            assert enc.read(0.01).ok
            device.device_read()
            device.device_write(format_reply(1.0, 3) + format_reply(2.0, 3))
            sample = enc.read(0.02)
            assert not sample.ok and "unsolicited" in sample.status
            assert sample.position_m == pytest.approx(1e-3)
            assert enc.stats()["unsolicited"] == 1
            assert device.device_read() == b""
            device.device_write(format_reply(3.0, 3))
            enc.read(0.03)
            assert device.device_read() == b"\x02"
            assert enc.stats()["bytes_discarded"] >= 17
            device.device_write(format_reply(4.0, 3))
            sample = enc.read(0.04)
            assert sample.ok and sample.position_m == pytest.approx(4e-3)

    def test_long_run_without_lf_is_one_bad_frame_then_resync_on_lf(
            self, device: InProcessLink) -> None:
        with self.open(device) as enc:
            enc.read(0.0)
            device.device_write(b"x" * 40)
            enc.read(0.01)
            device.device_read()
            device.device_write(b"yyy\r\n")
            sample = enc.read(0.02)
            assert enc.stats()["frames_bad"] == 1
            assert "without LF" in sample.status
            device.device_write(format_reply(7.0, 3))
            assert enc.read(0.03).position_m == pytest.approx(7e-3)

    def test_max_speed_rejects_an_implausible_step_and_recovers(
            self, device: InProcessLink) -> None:
        with self.open(device, max_speed_m_per_s=0.1) as enc:
            enc.read(0.0)
            device.device_write(format_reply(1.0, 3))
            assert enc.read(0.01).ok
            device.device_write(format_reply(11.0, 3))
            sample = enc.read(0.02)
            assert not sample.ok and "implausible jump" in sample.status
            assert sample.position_m == pytest.approx(1e-3)
            device.device_write(format_reply(1.5, 3))
            sample = enc.read(0.03)
            assert sample.ok and sample.position_m == pytest.approx(1.5e-3)

    def test_timeout_counts_and_resyncs_without_clearing_ok(self, device: InProcessLink) -> None:
        with self.open(device, request_timeout_s=0.02, stale_limit_s=0.1) as enc:
            enc.read(0.0)
            device.device_write(format_reply(1.0, 3))
            enc.read(0.01)
            device.device_read()
            assert enc.read(0.02).ok
            sample = enc.read(0.035)
            assert sample.ok and enc.stats()["timeouts"] == 1
            assert device.device_read() == b""
            enc.read(0.045)
            assert device.device_read() == b"\x02"

    def test_stats_report_every_counter(self, device: InProcessLink) -> None:
        with self.open(device) as enc:
            enc.read(0.0)
            device.device_write(format_reply(1.0, 3))
            enc.read(0.004)
            stats = enc.stats()
        assert stats["frames_good"] == 1 and stats["bytes_in"] == 17
        assert stats["last_sample_age_s"] == pytest.approx(0.004 - CHAR_S)
        assert {"frames_bad", "timeouts", "last_error", "last_sample_age_s"} <= set(stats)


class TestPeriodAndConfig:
    def test_min_period_is_request_plus_reply_on_the_line(self, device: InProcessLink) -> None:
        with HeidenhainNdEncoder(device.url) as enc:
            assert enc.min_period_s() == pytest.approx(5.15625e-3)
        with HeidenhainNdEncoder(device.url, baud=9600, bytesize=8, parity="N") as enc:
            assert enc.min_period_s() == pytest.approx(18 * 11 / 9600)

    def test_period_faster_than_the_link_is_rejected_with_the_budget(
            self, device: InProcessLink) -> None:
        with HeidenhainNdEncoder(device.url) as enc:
            enc.check_period(0.00516)
            with pytest.raises(DriverConfigError, match=r"5\.16 ms at 38400 baud 7E2") as info:
                enc.check_period(0.001)
        assert info.value.key == "controller.period_s"
        with pytest.raises(DriverConfigError, match="faster than the encoder link"):
            HeidenhainNdEncoder(device.url, period_s=0.001)

    def test_stale_limit_shorter_than_the_period_is_rejected(self,
                                                             device: InProcessLink) -> None:
        with pytest.raises(DriverConfigError) as info:
            HeidenhainNdEncoder(device.url, stale_limit_s=0.008, period_s=0.010)
        assert info.value.key == "encoder.stale_limit_s"

    def test_timeout_shorter_than_the_exchange_is_rejected(self, device: InProcessLink) -> None:
        with pytest.raises(DriverConfigError) as info:
            HeidenhainNdEncoder(device.url, request_timeout_s=0.004)
        assert info.value.key == "encoder.request_timeout_s"

    def test_from_config_builds_the_driver(self, device: InProcessLink) -> None:
        cfg = {"driver": "heidenhain-nd", "port": device.url, "baud": 9600, "frame": "8N2",
               "scale_m_per_unit": 1e-3, "offset_m": 0.1, "sign": -1, "inch": "convert",
               "request_timeout_s": 0.1, "stale_limit_s": 0.2, "max_speed_m_per_s": 1}
        with HeidenhainNdEncoder.from_config(cfg, period_s=0.025) as enc:
            assert (enc.baud, str(enc.frame)) == (9600, "8N2")

    @pytest.mark.parametrize(("cfg", "key"), [
        ({"baud": "fast"}, "encoder.baud"),
        ({"baud": True}, "encoder.baud"),
        ({"baud": -1}, "encoder.baud"),
        ({"bauds": 9600}, "encoder.bauds"),
        ({"frame": "7X2"}, "encoder.frame"),
        ({"frame": "7E2", "parity": "E"}, "encoder.frame"),
        ({"parity": "mark"}, "encoder.parity"),
        ({"bytesize": 6}, "encoder.bytesize"),
        ({"stopbits": 3}, "encoder.stopbits"),
        ({"sign": 0}, "encoder.sign"),
        ({"scale_m_per_unit": 0.0}, "encoder.scale_m_per_unit"),
        ({"offset_m": float("nan")}, "encoder.offset_m"),
        ({"inch": "maybe"}, "encoder.inch"),
        ({"max_speed_m_per_s": -1.0}, "encoder.max_speed_m_per_s"),
        ({"parity_check": 1}, "encoder.parity_check"),
    ])
    def test_bad_config_names_the_key(self, device: InProcessLink, cfg: dict[str, Any],
                                      key: str) -> None:
        with pytest.raises(DriverConfigError) as info:
            HeidenhainNdEncoder.from_config({"port": device.url, **cfg})
        assert info.value.key == key

    def test_missing_port_names_the_key(self) -> None:
        with pytest.raises(DriverConfigError) as info:
            HeidenhainNdEncoder.from_config({"baud": 9600}, key_prefix="axis.encoder")
        assert info.value.key == "axis.encoder.port"

    def test_port_that_cannot_be_opened_is_a_driver_error(self) -> None:
        with pytest.raises(DriverError, match="cannot open encoder port"):
            HeidenhainNdEncoder("/nonexistent/ttyUSB9")
        with pytest.raises(DriverError, match="no emulator holds"):
            HeidenhainNdEncoder("ndsim://nobody-here")

    def test_registry_name_resolves_to_the_driver(self) -> None:
        assert encoder_class("heidenhain-nd") is HeidenhainNdEncoder


class TestLifecycle:
    def test_close_is_idempotent_and_frees_the_port(self, device: InProcessLink) -> None:
        enc = HeidenhainNdEncoder(device.url)
        assert device.host_open
        enc.close()
        enc.close()
        assert not device.host_open
        with pytest.raises(DriverError, match="closed"):
            enc.read(0.0)

    def test_context_manager_closes(self, device: InProcessLink) -> None:
        with HeidenhainNdEncoder(device.url):
            pass
        assert not device.host_open


class TestLoopUrl:
    def test_echo_only_line_never_yields_a_value_and_counts_timeouts(self) -> None:
        with HeidenhainNdEncoder("loop://", request_timeout_s=0.02, stale_limit_s=0.05) as enc:
            samples = [enc.read(k * 0.01) for k in range(50)]
            stats = enc.stats()
        assert not any(s.ok for s in samples)
        assert stats["timeouts"] >= 10 and stats["frames_good"] == 0
        assert "timeout" in samples[-1].status

    def test_loopback_plug_played_as_the_device(self) -> None:
        with HeidenhainNdEncoder("loop://") as enc:
            enc.read(0.0)
            assert enc.port.read(enc.port.in_waiting) == b"\x02"
            enc.port.write(b"+    42.000    \r\n")
            sample = enc.read(0.01)
        assert sample.ok and sample.position_m == pytest.approx(0.042)
