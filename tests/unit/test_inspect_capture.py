"""The CAN capture (a second bus on the channel) and its CiA 301 / CiA 408 decoding."""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from structlog.testing import capture_logs

from asmcd.capture import CanCapture, _Recorder
from asmcd.config import config_from_mapping
from asmcd.errors import ConfigError
from asmcd.inspect.can_capture import Cia408Decoder, summarize_capture
from drivers import cia408_protocol as p

NODE = 32
COB = p.CobIds.for_node(NODE)
_channels = itertools.count()
CANDUMP_LINE = re.compile(r"^\(\d+\.\d{6}\) \S+ [0-9A-F]{3}#[0-9A-F]*( [RT])?$")


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"inspect-capture-{next(_channels)}"


def _frames() -> list[can.Message]:
    """What a valve link carries: NMT, setpoint + SYNC, status, heartbeats, an EMCY."""

    def msg(can_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)

    frames = [msg(COB.nmt, p.nmt_payload(p.NMT_START, NODE))]
    for raw in (0, 1638, -1638):
        frames.append(msg(COB.rpdo, p.CONTROL_WORD_ACTIVE.to_bytes(2, "little")
                          + raw.to_bytes(2, "little", signed=True)))
        frames.append(msg(COB.sync, b""))
        frames.append(msg(COB.tpdo, p.status_word_for(p.STATE_BY_RMHD[0b1111]).to_bytes(
            2, "little") + raw.to_bytes(2, "little", signed=True)))
    frames.append(msg(COB.heartbeat, p.heartbeat_payload(p.NMT_STATE_OPERATIONAL)))
    frames.append(msg(COB.master_heartbeat, p.heartbeat_payload(p.NMT_STATE_OPERATIONAL)))
    frames.append(msg(COB.emcy, p.encode_emcy(p.Emcy(p.EMCY_HEARTBEAT, 0x11))))
    return frames


def _capture_of(channel: str, path: Path) -> tuple[CanCapture, list[can.Message]]:
    capture = CanCapture(path, interface="virtual", channel=channel)
    assert capture.start()
    frames = _frames()
    with can.Bus(interface="virtual", channel=channel) as sender:
        for frame in frames:
            sender.send(frame)
        capture.stop()
    return capture, frames


def test_a_log_capture_is_candump_L_format_with_every_frame_sent(tmp_path: Path,
                                                                  channel: str) -> None:
    capture, frames = _capture_of(channel, tmp_path / "can.log")
    lines = (tmp_path / "can.log").read_text().splitlines()
    assert len(lines) == len(frames)
    assert all(CANDUMP_LINE.match(line) for line in lines), lines[:3]
    assert lines[1].split()[2] == f"{COB.rpdo:03X}#07000000"
    stats = capture.stats()
    assert stats["frames"] == stats["written"] == len(frames) and stats["write_errors"] == 0


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_captures_read_back_with_python_cans_log_reader(
        tmp_path: Path, channel: str, suffix: str) -> None:
    path = tmp_path / f"can{suffix}"
    _, frames = _capture_of(channel, path)
    back = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [
        (m.arbitration_id, bytes(m.data)) for m in frames]


def test_a_capture_that_cannot_open_its_bus_is_logged_and_never_raises(tmp_path: Path) -> None:
    capture = CanCapture(tmp_path / "can.log", interface="no-such-interface", channel="x")
    with capture_logs() as logs:
        assert capture.start() is False
        assert capture.stop()["running"] is False
    assert logs[0]["event"] == "can_capture_failed"
    assert "control runs on" in logs[0]["note"]
    assert capture.failure is not None


def test_a_capture_file_that_cannot_be_created_is_logged_and_never_raises(
        tmp_path: Path, channel: str) -> None:
    (tmp_path / "a-file").write_text("")
    capture = CanCapture(tmp_path / "a-file" / "can.log", interface="virtual", channel=channel)
    with capture_logs() as logs:
        assert capture.start() is False
    assert logs[0]["event"] == "can_capture_failed"


def test_a_failing_writer_is_counted_and_reported_once() -> None:
    class Full(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            raise OSError(28, "No space left on device")

    reported: list[str] = []
    recorder = _Recorder(Full(), reported.append)
    for frame in _frames()[:3]:
        recorder.on_message_received(frame)
    assert (recorder.frames, recorder.written, recorder.write_errors) == (3, 0, 3)
    assert len(reported) == 1 and "No space left" in reported[0]


def test_the_run_id_goes_into_the_file_name_and_a_bad_suffix_names_the_key(
        tmp_path: Path) -> None:
    capture = CanCapture(tmp_path / "can-{run}.blf", interface="virtual", channel="c",
                         run_id="20240131T120000Z-7")
    assert capture.path.name == "can-20240131T120000Z-7.blf"
    base = {"loop": {"period_s": 0.01}, "encoder": {"driver": "x"}, "valve": {"driver": "y"},
            "axis": {"min_position_m": 0.0, "max_position_m": 0.5, "max_speed_m_per_s": 0.1,
                     "following_error_m": 0.01, "min_following_error_m": 0.002}}
    config = config_from_mapping({**base, "capture": {"can_file": "/var/log/can.asc"}})
    assert config.capture.can_file == Path("/var/log/can.asc")
    assert config_from_mapping(base).capture.can_file is None
    with pytest.raises(ConfigError) as err:
        config_from_mapping({**base, "capture": {"can_file": "/var/log/can.pcap"}})
    assert err.value.key == "capture.can_file" and ".blf, .asc, .log" in str(err.value)


def test_frames_decode_into_readable_cia301_and_cia408_lines() -> None:
    decoder = Cia408Decoder(NODE)
    texts = [decoder.decode(m) for m in _frames()]
    assert [d.kind for d in texts[:4]] == ["nmt", "setpoint", "sync", "status"]
    assert texts[0].text == "NMT start node 32"
    assert texts[4].text == ("control word 0x0007 (ACTIVE), spool setpoint +10.00 % "
                             "(raw 1638)")
    assert texts[6].text == "status word 0x000F (ACTIVE), spool actual +10.00 %"
    assert texts[-3].text == "node 32: operational"
    assert texts[-2].kind == "master_heartbeat"
    assert "EMCY 0x8130 (life guard or heartbeat error)" in texts[-1].text
    sdo = can.Message(arbitration_id=COB.sdo_rx, data=bytes([0x2F, 0x42, 0x60, 0, 1, 0, 0, 0]),
                      is_extended_id=False)
    assert decoder.decode(sdo).text == "SDO write 0x6042.00 = 0x01"
    abort = can.Message(arbitration_id=COB.sdo_tx,
                        data=bytes([0x80, 0x42, 0x60, 0, 0, 0, 0x02, 0x06]),
                        is_extended_id=False)
    assert decoder.decode(abort).text == "SDO abort 0x6042.00, code 0x06020000"
    short = can.Message(arbitration_id=COB.rpdo, data=b"\x07", is_extended_id=False)
    assert decoder.decode(short).text.startswith("malformed (1 bytes")


def _write_candump(path: Path, times_s: list[float]) -> None:
    lines = [f"({1.7e9 + t:.6f}) can0 {COB.rpdo:03X}#07000000" for t in times_s]
    lines.insert(3, f"({1.7e9 + times_s[3]:.6f}) can0 {COB.emcy:03X}#3081110000000000")
    path.write_text("\n".join(lines) + "\n")


def test_setpoint_intervals_late_frames_and_events_of_a_capture(tmp_path: Path) -> None:
    times = [0.01 * k for k in range(50)]
    times[30:] = [t + 0.015 for t in times[30:]]  # one interval of 25 ms
    path = tmp_path / "dump.log"
    _write_candump(path, times)
    summary = summarize_capture(path, frames=5)
    assert summary.node_id == NODE and summary.node_id_source == "guessed from the PDO traffic"
    assert summary.by_kind == {"setpoint": 50, "emcy": 1}
    sp = summary.setpoint
    assert sp["frames"] == 50 and sp["late_intervals"] == 1
    assert sp["interval_p50_s"] == pytest.approx(0.01, abs=1e-6)
    assert sp["interval_max_s"] == pytest.approx(0.025, abs=1e-6)
    assert any("EMCY 0x8130" in e for e in summary.events)
    assert len(summary.lines) == 5 and "setpoint" in summary.lines[0]


def test_a_capture_cut_short_is_read_up_to_the_damage_with_a_note(tmp_path: Path,
                                                                   channel: str) -> None:
    path = tmp_path / "can.blf"
    capture = CanCapture(path, interface="virtual", channel=channel)
    assert capture.start()
    with can.Bus(interface="virtual", channel=channel) as sender:
        for _ in range(3000):
            sender.send(can.Message(arbitration_id=COB.rpdo, data=b"\x07\x00\x00\x00",
                                    is_extended_id=False))
        capture.stop()
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:len(data) // 2])
    summary = summarize_capture(cut, node_id=NODE)
    assert 0 < summary.frames < 3000
    assert any("cut short" in n for n in summary.notes)
    text = tmp_path / "cut.log"
    text.write_text(f"({1.7e9:.6f}) can0 {COB.rpdo:03X}#07000000\n({1.7e9 + 0.01:.6f}) can0 2")
    summary = summarize_capture(text, node_id=NODE)
    assert summary.frames == 1 and any("reading stopped after frame 1" in n
                                       for n in summary.notes)
