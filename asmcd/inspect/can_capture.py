"""Decoding a CAN capture of the valve link: CiA 301 / CiA 408 frames as readable lines.

A capture is what :mod:`asmcd.capture` (``[capture] can_file``, ``asmcd rig
--capture``), Vector tools or ``candump -L`` wrote: ``.blf``, ``.asc`` or candump
``.log``, read with python-can's readers (chosen by content, not by suffix). Each
frame is decoded against the valve's COB-IDs (:class:`~drivers.cia408_protocol.CobIds`
of its node id; from the run's configuration, ``--node-id``, or guessed from the
PDO traffic): NMT, SYNC, EMCY, the setpoint RPDO (control word + spool setpoint),
the status TPDO (status word + spool actual), heartbeats, SDO (bring-up), SocketCAN
error frames.

The summary gives frame counts per service, the interval statistics of the
setpoint PDO (one per control cycle: its jitter is the loop's, seen from the bus),
of the status PDO and of the valve's heartbeat, and the events: NMT commands,
EMCY, heartbeat state changes, control-word and status-word (valve state)
changes, SDO aborts, error frames. A capture cut short (the daemon killed with
the writer's buffer unflushed) is read up to the damage, with a note.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from asmcd.inspect.errors import InspectError
from drivers import cia408_protocol as p
from drivers.errors import ProtocolError

_PDO = struct.Struct("<Hh")
_GUESS_FRAMES = 5000
_MAX_EVENTS = 500
_DEFAULT_NODE = 32

_NMT_COMMANDS = {p.NMT_START: "start", p.NMT_STOP: "stop",
                 p.NMT_PRE_OPERATIONAL: "enter pre-operational",
                 p.NMT_RESET_NODE: "reset node",
                 p.NMT_RESET_COMMUNICATION: "reset communication"}


def _state_name(word: int, *, control: bool) -> str:
    state = p.control_word_target(word) if control else p.state_from_status_word(word)
    if state is None:
        return "invalid"
    name = state.name
    if control and word & p.BIT_R:
        name += " + reset fault"
    return name


def _percent(raw: int) -> str:
    return f"{p.raw_to_fraction(raw) * 100.0:+.2f} %"


@dataclass(frozen=True, slots=True)
class Decoded:
    """One frame: its time (capture clock, s), service and readable text."""

    t_s: float
    kind: str
    can_id: int
    text: str

    def line(self, t0_s: float) -> str:
        return f"{self.t_s - t0_s:12.6f}  {self.can_id:03X}  {self.kind:<16} {self.text}"


class Cia408Decoder:
    """Frames of one valve node (and the host, master node) as :class:`Decoded`."""

    def __init__(self, node_id: int = _DEFAULT_NODE, master_node_id: int = 1) -> None:
        self.node_id = node_id
        self.cob = p.CobIds.for_node(node_id, master_node_id)
        c = self.cob
        self._kinds = {c.nmt: "nmt", c.sync: "sync", c.emcy: "emcy", c.rpdo: "setpoint",
                       c.tpdo: "status", c.heartbeat: "heartbeat",
                       c.master_heartbeat: "master_heartbeat", c.sdo_rx: "sdo_request",
                       c.sdo_tx: "sdo_response"}

    def kind(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return "error_frame"
        if msg.is_extended_id or msg.is_remote_frame:
            return "other"
        return self._kinds.get(msg.arbitration_id, "other")

    def decode(self, msg: can.Message) -> Decoded:
        kind = self.kind(msg)
        data = bytes(msg.data)
        t_s = float(msg.timestamp or 0.0)
        text = self._text(kind, msg.arbitration_id, data)
        return Decoded(t_s, kind, msg.arbitration_id, text)

    def _text(self, kind: str, can_id: int, data: bytes) -> str:
        try:
            return self._describe(kind, can_id, data)
        except (struct.error, ProtocolError, IndexError) as err:
            return f"malformed ({len(data)} bytes {data.hex(' ')}): {err}"

    def _describe(self, kind: str, can_id: int, data: bytes) -> str:
        if kind == "error_frame":
            text, lost = p.describe_error_frame(can_id, data)
            return text + (" (link lost)" if lost else "")
        if kind == "nmt":
            command, node = data[0], data[1]
            target = "all nodes" if node == 0 else f"node {node}"
            return f"NMT {_NMT_COMMANDS.get(command, f'command 0x{command:02X}')} {target}"
        if kind == "sync":
            return "SYNC" + (f" counter {data[0]}" if data else "")
        if kind == "emcy":
            return f"node {self.node_id}: {p.decode_emcy(data)}"
        if kind == "setpoint":
            word, raw = _PDO.unpack_from(data)
            return (f"control word 0x{word:04X} ({_state_name(word, control=True)}), "
                    f"spool setpoint {_percent(raw)} (raw {raw})")
        if kind == "status":
            word, raw = _PDO.unpack_from(data)
            return (f"status word 0x{word:04X} ({_state_name(word, control=False)}), "
                    f"spool actual {_percent(raw)}")
        if kind in ("heartbeat", "master_heartbeat"):
            node = can_id - 0x700
            state = data[0] & 0x7F
            return f"node {node}: {p.NMT_STATE_NAMES.get(state, f'state 0x{state:02X}')}"
        if kind in ("sdo_request", "sdo_response"):
            return _sdo_text(kind == "sdo_request", data)
        return f"id 0x{can_id:X} [{len(data)}] {data.hex(' ')}"


def _sdo_text(request: bool, data: bytes) -> str:
    command = data[0]
    specifier = command >> 5
    ref = (f"0x{struct.unpack_from('<H', data, 1)[0]:04X}.{data[3]:02X}"
           if len(data) >= 4 else "?")
    if specifier == 4:
        code = struct.unpack_from("<I", data, 4)[0] if len(data) >= 8 else 0
        return f"SDO abort {ref}, code 0x{code:08X}"
    expedited = command & 0x02
    unused = (command >> 2) & 0x03 if command & 0x01 else 0
    value = data[4:8 - unused] if expedited else b""
    shown = f" = 0x{int.from_bytes(value, 'little'):0{2 * len(value)}X}" if value else ""
    if request:
        if specifier == 1:
            return f"SDO write {ref}{shown}"
        if specifier == 2:
            return f"SDO read {ref}"
        return f"SDO segment request (0x{command:02X})"
    if specifier == 3:
        return f"SDO write confirmed {ref}"
    if specifier == 2:
        return f"SDO read answer {ref}{shown}"
    return f"SDO segment (0x{command:02X})"


def _reader(path: Path) -> can.io.generic.MessageReader:
    with open(path, "rb") as handle:
        head = handle.read(64)
    if head.startswith(b"LOGG"):
        return can.BLFReader(str(path))
    first = head.lstrip().lower()
    if first.startswith((b"date ", b"base ")):
        return can.ASCReader(str(path), relative_timestamp=False)
    if first.startswith(b"("):
        return can.CanutilsLogReader(str(path))
    raise InspectError(f"{path}: not a CAN capture python-can reads (.blf, .asc, candump .log); "
                       f"it starts with {head[:16]!r}")


def read_frames(path: str | Path, notes: list[str] | None = None) -> Iterator[can.Message]:
    """The frames of a capture in file order; damage ends the iteration with a note."""
    path = Path(path)
    try:
        reader = _reader(path)
    except OSError as err:
        raise InspectError(f"{path}: cannot read: {err.strerror or err}") from err
    count = 0
    try:
        for msg in reader:
            count += 1
            yield msg
    except (can.CanError, ValueError, struct.error, zlib.error, EOFError, OSError,
            IndexError) as err:
        if notes is not None:
            notes.append(f"{path.name}: reading stopped after frame {count} ({err!r}): the "
                         "rest of the file is damaged or cut short")
    else:
        expected = getattr(reader, "object_count", None)
        if notes is not None and isinstance(expected, int):
            if expected == 0 and count:
                notes.append(f"{path.name}: the BLF header was never completed (the capture "
                             "was not stopped cleanly); frames read up to the end of the data")
            elif count < expected:
                notes.append(f"{path.name}: the BLF header counts {expected} objects, "
                             f"{count} frames read: the file is cut short")
    finally:
        reader.stop()


def guess_node_id(frames: list[can.Message]) -> int | None:
    """The valve's node id from the predefined PDO / heartbeat COB-IDs seen most often."""
    ids = np.array([m.arbitration_id for m in frames if not m.is_extended_id
                    and not m.is_error_frame], dtype=np.int64)
    if not ids.size:
        return None
    for low, high in ((0x181, 0x1FF), (0x201, 0x27F), (0x702, 0x77F)):
        hits = ids[(ids >= low) & (ids <= high)] & 0x7F
        if hits.size:
            return int(np.bincount(hits).argmax())
    return None


def interval_stats(t_s: np.ndarray[Any, np.dtype[np.float64]]) -> dict[str, Any]:
    """Count and interval figures (s) of one periodic frame's times."""
    out: dict[str, Any] = {"frames": int(t_s.size)}
    if t_s.size < 2:
        return out
    d = np.diff(t_s)
    p50, p99 = np.percentile(d, [50, 99])
    out.update(interval_mean_s=float(d.mean()), interval_std_s=float(d.std()),
               interval_min_s=float(d.min()), interval_p50_s=float(p50),
               interval_p99_s=float(p99), interval_max_s=float(d.max()),
               late_intervals=int((d > 1.5 * p50).sum()))
    return out


@dataclass(slots=True)
class CaptureSummary:
    """What one capture shows; ``lines`` are the first decoded frames when asked."""

    path: str
    node_id: int
    node_id_source: str
    frames: int = 0
    first_unix_s: float = math.nan
    last_unix_s: float = math.nan
    by_kind: dict[str, int] = field(default_factory=dict)
    setpoint: dict[str, Any] = field(default_factory=dict)
    status: dict[str, Any] = field(default_factory=dict)
    heartbeat: dict[str, Any] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    events_omitted: int = 0
    lines: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.last_unix_s - self.first_unix_s

    def as_json(self) -> dict[str, Any]:
        return {**asdict(self), "duration_s": self.duration_s}


def summarize_capture(path: str | Path, *, node_id: int | None = None,
                      frames: int = 0) -> CaptureSummary:
    """Decode ``path`` (see the module docstring); ``frames``: how many lines to keep."""
    path = Path(path)
    notes: list[str] = []
    stream = read_frames(path, notes)
    head: list[can.Message] = []
    for msg in stream:
        head.append(msg)
        if len(head) >= _GUESS_FRAMES:
            break
    source = "given"
    if node_id is None:
        guessed = guess_node_id(head)
        node_id, source = (guessed, "guessed from the PDO traffic") if guessed else (
            _DEFAULT_NODE, "default")
    decoder = Cia408Decoder(node_id)
    summary = CaptureSummary(str(path), node_id, source, notes=notes)
    times: dict[str, list[float]] = {"setpoint": [], "status": [], "heartbeat": []}
    counts: dict[str, int] = {}
    last_word: dict[str, int] = {}
    last_heartbeat: int | None = None
    t0: float | None = None

    def event(msg: can.Message, text: str) -> None:
        if len(summary.events) < _MAX_EVENTS:
            summary.events.append(f"{float(msg.timestamp) - (t0 or 0.0):12.6f}  {text}")
        else:
            summary.events_omitted += 1

    def frames_iter() -> Iterator[can.Message]:
        yield from head
        yield from stream

    for msg in frames_iter():
        if t0 is None:
            t0 = float(msg.timestamp or 0.0)
        kind = decoder.kind(msg)
        counts[kind] = counts.get(kind, 0) + 1
        summary.frames += 1
        t_s = float(msg.timestamp or 0.0)
        if kind in times:
            times[kind].append(t_s)
        if len(summary.lines) < frames:
            summary.lines.append(decoder.decode(msg).line(t0))
        if kind in ("setpoint", "status") and len(msg.data) >= 2:
            word = int.from_bytes(bytes(msg.data[:2]), "little")
            if last_word.get(kind) != word:
                last_word[kind] = word
                event(msg, f"{kind} {decoder.decode(msg).text}")
        elif kind == "heartbeat" and msg.data:
            state = msg.data[0] & 0x7F
            if state != last_heartbeat:
                last_heartbeat = state
                event(msg, f"valve heartbeat {decoder.decode(msg).text}")
        elif kind in ("nmt", "emcy", "error_frame") or (
                kind == "sdo_response" and msg.data and msg.data[0] >> 5 == 4):
            event(msg, decoder.decode(msg).text)
        if summary.frames == 1:
            summary.first_unix_s = t_s
        summary.last_unix_s = t_s
    if not summary.frames:
        notes.append(f"{path.name}: no frames")
    summary.by_kind = counts
    summary.setpoint = interval_stats(np.asarray(times["setpoint"], dtype=np.float64))
    summary.status = interval_stats(np.asarray(times["status"], dtype=np.float64))
    summary.heartbeat = interval_stats(np.asarray(times["heartbeat"], dtype=np.float64))
    return summary
