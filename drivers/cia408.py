"""The servo valve as a CANopen CiA 408 device: bring-up over SDO/NMT, one setpoint PDO per cycle.

Bring-up (:meth:`Cia408Valve.start`, blocking, before the loop) uses the ``canopen``
library: a :class:`canopen.RemoteNode` over the valve's EDS (default: the emulator's
``drivers/emulators/cia408_valve.eds``) for SDO and heartbeat/EMCY decoding. canopen needs
a receive thread for its blocking SDO client, so ``start()`` runs a python-can
:class:`can.Notifier` (20 ms receive timeout, so that it stops quickly) for exactly its
own duration, then stops it. From then on the loop thread owns the bus alone: ``poll()``
drains it with non-blocking ``recv(0)`` and ``command()`` sends. A Notifier and manual
``recv()`` never run at the same time.

The sequence in ``start()``: wait for a boot-up or heartbeat of the node, or an SDO answer
(a valve with its heartbeat off that booted before the daemon); check the device type
0x1000 (low 16 bits 408); NMT pre-operational; leave HOLD/ACTIVE, and reset a fault by a
rising edge of control-word bit 3; SDO writes of device mode 0x6042 = 1 (setpoint from
the bus), control mode 0x6043, setpoint and hold setpoint 0x6314 = 0 (so that HOLD
centres the spool), heartbeat producer 0x1017, the setpoint RPDO and status TPDO
(communication 0x1400+n / 0x1800+n, mapping 0x1600+n / 0x1A00+n), master heartbeat
consumer 0x1016.01; NMT start; control words DISABLED -> HOLD -> ACTIVE over SDO, each
step confirmed from the status word 0x6041 read over SDO. Control words go over SDO so
that no setpoint PDO is sent before the loop runs: the valve arms its RPDO deadline on
the first one it receives.

RPDO timeout: the CiA 301 RPDO event timer 0x1400+n sub 5 (ms) is the deadline the valve
monitors on the setpoint PDO (CiA 301 "RPDO timeout", EMCY 0x8250); no vendor object is
needed, and a valve whose EDS lacks it fails bring-up with a clear SDO error.

Per cycle: ``command(u)`` sends exactly one RPDO (control word ACTIVE 0x0007 + INT16
setpoint 0x6300.01, 16384 = +100 %), followed by a SYNC when ``sync`` is on (default):
the status TPDO is then synchronous (transmission type 1), so the valve samples its
status right after taking the setpoint and the host has it at its next ``poll()``;
deterministic in lock-step. With ``sync = false`` the TPDO is event-timer driven. The
safe state is HOLD: ``safe()`` sends one RPDO with control word HOLD 0x0003 and setpoint
0, effective the moment the valve processes it, independent of the setpoint channel,
since HOLD follows the hold setpoint written 0 at start.

Supervision in ``poll()``: valve heartbeat age, TPDO age, EMCY, fault states in the
status word, NMT state in the heartbeat (a boot-up means the valve rebooted), SocketCAN
error frames (bus off / error passive), send and receive errors. The first fault is
latched into :attr:`ValveStatus.fault` until :meth:`reset_fault` or :meth:`start`. The
time of a received frame is the ``now_s`` of the ``poll()`` that read it (the loop
clock); python-can's wall-clock stamps are not used. ``poll()`` also produces the
master heartbeat (0x700 + master node id, 0x05) that the valve consumes.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import can
import canopen
from canopen import SdoAbortedError, SdoCommunicationError

from drivers import cia408_protocol as p
from drivers.base import Valve, ValveState, ValveStatus
from drivers.errors import (
    DeviceFaultError,
    DeviceTimeoutError,
    DriverConfigError,
    DriverError,
    ProtocolError,
)

logger = logging.getLogger(__name__)

_EPS_S = 1e-9
_MAX_FRAMES_PER_POLL = 1024
_NOTIFIER_TIMEOUT_S = 0.02
_STATE_RECHECK_S = 0.005
_MS_MAX = 0xFFFF
_STOP_NMT = {"stopped": p.NMT_STOP, "pre-operational": p.NMT_PRE_OPERATIONAL}
_COB_ID_KEYS = tuple(f.name for f in fields(p.CobIds))


def _ms(seconds: float) -> int:
    return round(seconds * 1000.0)


@dataclass(frozen=True)
class Cia408Settings:
    """How to reach and configure the valve; defaults are CiA 301 / CiA 408.

    Times are seconds; those written to the valve are sent in ms (UNSIGNED16, so at most
    65.535 s). A timeout of 0 switches that supervision off. ``interface`` / ``channel``
    / ``bitrate`` left None follow python-can's own configuration (environment
    CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE, then can.conf). ``cob_ids`` overrides
    fields of :class:`~drivers.cia408_protocol.CobIds`; ``objects`` the object locations.
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    node_id: int = 32
    master_node_id: int = 1
    eds: str | None = None
    expect_device_type: bool = True
    device_profile: int = p.DEVICE_PROFILE_CIA408
    control_mode: int = p.CONTROL_MODE_SPOOL_CLOSED_LOOP
    #: Valve heartbeat: the producer time written to 0x1017, and the host's timeout on it.
    valve_heartbeat_period_s: float = 0.1
    heartbeat_timeout_s: float = 0.3
    #: Master heartbeat: produced by poll(); the valve's consumer time 0x1016.01.
    master_heartbeat_period_s: float = 0.1
    master_heartbeat_timeout_s: float = 0.3
    #: Setpoint deadline monitored by the valve (RPDO event timer 0x1400+n sub 5).
    rpdo_timeout_s: float = 0.3
    #: Host timeout on the status TPDO.
    status_timeout_s: float = 0.3
    rpdo_number: int = 1
    tpdo_number: int = 1
    rpdo_mapping: tuple[p.ObjectRef, ...] = (p.DEFAULT_OBJECTS.control_word,
                                             p.DEFAULT_OBJECTS.spool_setpoint)
    tpdo_mapping: tuple[p.ObjectRef, ...] = (p.DEFAULT_OBJECTS.status_word,
                                             p.DEFAULT_OBJECTS.spool_actual)
    #: Write the PDO communication and mapping objects (False: only the RPDO deadline).
    configure_pdos: bool = True
    sync: bool = True
    tpdo_event_period_s: float = 0.01
    #: Write 0 to the hold setpoint 0x6314.01 so that HOLD (the safe state) centres the spool.
    centre_hold_setpoint: bool = True
    boot_timeout_s: float = 5.0
    sdo_timeout_s: float = 0.3
    state_timeout_s: float = 1.0
    stop_nmt: str = "stopped"
    cob_ids: Mapping[str, int] = field(default_factory=dict)
    objects: p.Cia408Objects = p.DEFAULT_OBJECTS

    def __post_init__(self) -> None:
        def bad(key: str, reason: str) -> DriverConfigError:
            return DriverConfigError(f"valve.{key}", reason)

        if not 1 <= self.node_id <= 127:
            raise bad("node_id", f"{self.node_id} is outside the CANopen node ids 1..127")
        if not 1 <= self.master_node_id <= 127:
            raise bad("master_node_id", f"{self.master_node_id} is outside 1..127")
        if self.master_node_id == self.node_id:
            raise bad("master_node_id", f"equals valve.node_id ({self.node_id})")
        if self.bitrate is not None and self.bitrate <= 0:
            raise bad("bitrate", f"{self.bitrate} is not a positive bit rate")
        for name in ("valve_heartbeat_period_s", "heartbeat_timeout_s",
                     "master_heartbeat_period_s", "master_heartbeat_timeout_s",
                     "rpdo_timeout_s", "status_timeout_s", "tpdo_event_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= _MS_MAX / 1000.0):
                raise bad(name, f"{value} is not a time in 0..65.535 s")
        for name in ("boot_timeout_s", "sdo_timeout_s", "state_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise bad(name, f"{value} is not a positive time")
        if self.heartbeat_timeout_s > 0.0 and not (
                0.0 < self.valve_heartbeat_period_s < self.heartbeat_timeout_s):
            raise bad("heartbeat_timeout_s",
                      f"{self.heartbeat_timeout_s} s must exceed valve_heartbeat_period_s "
                      f"({self.valve_heartbeat_period_s} s, not 0), or be 0 (off)")
        if self.master_heartbeat_timeout_s > 0.0 and not (
                0.0 < self.master_heartbeat_period_s < self.master_heartbeat_timeout_s):
            raise bad("master_heartbeat_timeout_s",
                      f"{self.master_heartbeat_timeout_s} s must exceed "
                      f"master_heartbeat_period_s ({self.master_heartbeat_period_s} s, not 0), "
                      "or be 0 (off)")
        if not self.sync and self.tpdo_event_period_s <= 0.0:
            raise bad("tpdo_event_period_s", "must be > 0 when valve.sync is false")
        for name in ("rpdo_number", "tpdo_number"):
            number = getattr(self, name)
            if not 1 <= number <= 512:
                raise bad(name, f"{number} is outside the PDO numbers 1..512")
            if number > 4 and name[:4] not in self.cob_ids:
                raise bad(name, f"PDO {number} has no predefined COB-ID; set "
                                f"valve.cob_ids.{name[:4]}")
        for key, value in self.cob_ids.items():
            if key not in _COB_ID_KEYS:
                raise bad(f"cob_ids.{key}", f"unknown service; known: {list(_COB_ID_KEYS)}")
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0x7FF:
                raise bad(f"cob_ids.{key}", f"{value!r} is not an 11-bit COB-ID")
        if not -128 <= self.control_mode <= 127:
            raise bad("control_mode", f"{self.control_mode} is not an INTEGER8")
        if self.stop_nmt not in _STOP_NMT:
            raise bad("stop_nmt", f"{self.stop_nmt!r}; choose one of {sorted(_STOP_NMT)}")
        o = self.objects
        if sorted(self.rpdo_mapping) != sorted((o.control_word, o.spool_setpoint)):
            raise bad("rpdo_mapping", f"must map exactly {o.control_word} (control word) and "
                                      f"{o.spool_setpoint} (spool setpoint), in any order")
        if o.status_word not in self.tpdo_mapping:
            raise bad("tpdo_mapping", f"must map {o.status_word} (status word)")


class _ConfigReader:
    """Typed access to one TOML table, every error naming its dotted key."""

    def __init__(self, mapping: Mapping[str, Any], prefix: str) -> None:
        self.mapping = mapping
        self.prefix = prefix

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}"

    def error(self, name: str, reason: str) -> DriverConfigError:
        return DriverConfigError(self.key(name), reason)

    def get(self, name: str, kind: str) -> Any:
        value = self.mapping[name]
        ok = {
            "int": isinstance(value, int) and not isinstance(value, bool),
            "float": isinstance(value, (int, float)) and not isinstance(value, bool),
            "bool": isinstance(value, bool),
            "str": isinstance(value, str),
        }[kind]
        if not ok:
            raise self.error(name, f"expected {'a number' if kind == 'float' else 'a ' + kind}, "
                                   f"got {value!r}")
        return float(value) if kind == "float" else value

    def refs(self, name: str) -> tuple[p.ObjectRef, ...]:
        value = self.mapping[name]
        if not isinstance(value, (list, tuple)) or not value:
            raise self.error(name, f"expected a list like ['0x6040.00', '0x6300.01'], "
                                   f"got {value!r}")
        return tuple(self.ref(name, item) for item in value)

    def ref(self, name: str, value: Any) -> p.ObjectRef:
        try:
            if isinstance(value, str):
                return p.ObjectRef.parse(value)
            if (isinstance(value, (list, tuple)) and len(value) == 2
                    and all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
                return p.ObjectRef(value[0], value[1])
        except ValueError as err:
            raise self.error(name, str(err)) from err
        raise self.error(name, f"expected an object like '0x6300.01', got {value!r}")

    def table(self, name: str) -> Mapping[str, Any]:
        value = self.mapping[name]
        if not isinstance(value, Mapping):
            raise self.error(name, f"expected a table, got {value!r}")
        return value


_KINDS: dict[str, str] = {
    "interface": "str", "channel": "str", "bitrate": "int", "node_id": "int",
    "master_node_id": "int", "eds": "str", "expect_device_type": "bool",
    "device_profile": "int", "control_mode": "int",
    "valve_heartbeat_period_s": "float", "heartbeat_timeout_s": "float",
    "master_heartbeat_period_s": "float", "master_heartbeat_timeout_s": "float",
    "rpdo_timeout_s": "float", "status_timeout_s": "float", "rpdo_number": "int",
    "tpdo_number": "int", "configure_pdos": "bool", "sync": "bool",
    "tpdo_event_period_s": "float", "centre_hold_setpoint": "bool",
    "boot_timeout_s": "float", "sdo_timeout_s": "float", "state_timeout_s": "float",
    "stop_nmt": "str",
}
_OBJECT_KEYS = tuple(f.name for f in fields(p.Cia408Objects)
                     if f.type in ("ObjectRef", p.ObjectRef))


def settings_from_config(mapping: Mapping[str, Any], prefix: str = "valve") -> Cia408Settings:
    """Validated settings from the ``[valve]`` table of the daemon's TOML configuration.

    Unknown keys are errors (a typo must not silently fall back to a default); ``driver``
    is accepted and ignored (the registry reads it). Raises DriverConfigError naming the key.
    """
    reader = _ConfigReader(mapping, prefix)
    values: dict[str, Any] = {}
    for name in mapping:
        if name == "driver":
            continue
        if name in _KINDS:
            values[name] = reader.get(name, _KINDS[name])
        elif name in ("rpdo_mapping", "tpdo_mapping"):
            values[name] = reader.refs(name)
        elif name == "cob_ids":
            values[name] = dict(reader.table(name))
        elif name == "objects":
            table = reader.table(name)
            overrides: dict[str, p.ObjectRef] = {}
            for key, value in table.items():
                if key not in _OBJECT_KEYS:
                    raise reader.error(f"objects.{key}",
                                       f"unknown object; known: {list(_OBJECT_KEYS)}")
                overrides[key] = reader.ref(f"objects.{key}", value)
            values[name] = p.Cia408Objects(**overrides)  # type: ignore[arg-type]
        else:
            known = sorted([*_KINDS, "driver", "rpdo_mapping", "tpdo_mapping", "cob_ids",
                            "objects"])
            raise reader.error(name, f"unknown key; known: {known}")
    try:
        return Cia408Settings(**values)
    except DriverConfigError as err:
        if prefix == "valve":
            raise
        raise DriverConfigError(err.key.replace("valve.", prefix + ".", 1), err.reason) from err


def _open_bus(settings: Cia408Settings) -> can.BusABC:
    kwargs: dict[str, Any] = {name: value for name, value in (
        ("interface", settings.interface), ("channel", settings.channel),
        ("bitrate", settings.bitrate)) if value is not None}
    try:
        return can.Bus(**kwargs)
    except (can.CanError, ValueError, ImportError, OSError) as err:
        shown = ", ".join(f"{k}={v!r}" for k, v in kwargs.items()) or "python-can defaults"
        raise DriverError(f"cannot open the valve's CAN bus ({shown}): {err}; set "
                          "valve.interface / valve.channel or CAN_INTERFACE / CAN_CHANNEL"
                          ) from err


class Cia408Valve(Valve):
    """The servo valve on CANopen (CiA 408); see the module docstring for the protocol."""

    def __init__(self, settings: Cia408Settings | None = None, *,
                 bus: can.BusABC | None = None) -> None:
        s = settings if settings is not None else Cia408Settings()
        self.settings = s
        o = s.objects
        eds = s.eds if s.eds is not None else str(p.DEFAULT_EDS_PATH)
        try:
            self._od = canopen.import_od(eds, s.node_id)
        except Exception as err:  # canopen raises OSError, configparser and value errors
            raise DriverConfigError("valve.eds", f"cannot read {eds}: {err}") from err
        self._eds = eds
        self._cob = p.CobIds.for_node(s.node_id, s.master_node_id, s.rpdo_number,
                                      s.tpdo_number, **dict(s.cob_ids))
        self._last_control_word = 0
        self._rpdo_layout = self._layout("rpdo_mapping", s.rpdo_mapping)
        self._tpdo_layout = self._layout("tpdo_mapping", s.tpdo_mapping)
        required = [o.device_type, o.status_word, o.control_word, o.device_mode, o.control_mode,
                    o.spool_setpoint, o.heartbeat_producer]
        if s.centre_hold_setpoint:
            required.append(o.hold_setpoint)
        if s.master_heartbeat_timeout_s > 0.0:
            required.append(o.heartbeat_consumer)
        for ref in required:
            self._variable(ref, "eds")

        self._own_bus = bus is None
        self._bus = bus if bus is not None else _open_bus(s)
        self._network = canopen.Network(self._bus)
        self._node = canopen.RemoteNode(s.node_id, self._od)
        self._network.add_node(self._node)
        self._node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout_s
        self._present = threading.Event()
        self._start_nmt_state: int | None = None
        self._node.nmt.add_heartbeat_callback(self._on_start_heartbeat)
        self._notifier: can.Notifier | None = None

        rpdo = self._rpdo_layout
        self._cw_struct, self._cw_offset = rpdo.field_struct(rpdo.position(o.control_word) or 0)
        self._sp_struct, self._sp_offset = rpdo.field_struct(
            rpdo.position(o.spool_setpoint) or 0)
        tpdo = self._tpdo_layout
        self._sw_struct, self._sw_offset = tpdo.field_struct(tpdo.position(o.status_word) or 0)
        actual_position = tpdo.position(o.spool_actual)
        self._actual_field = None if actual_position is None else tpdo.field_struct(
            actual_position)
        self._full_scale = p.FULL_SCALE
        self._rpdo_msg = can.Message(arbitration_id=self._cob.rpdo, is_extended_id=False,
                                     data=bytearray(rpdo.size))
        self._sync_msg = can.Message(arbitration_id=self._cob.sync, is_extended_id=False,
                                     data=bytearray())
        self._master_msg = can.Message(arbitration_id=self._cob.master_heartbeat,
                                       is_extended_id=False,
                                       data=bytearray(p.heartbeat_payload(
                                           p.NMT_STATE_OPERATIONAL)))
        self._handlers: dict[int, Callable[[bytearray, float], None]] = {
            self._cob.tpdo: self._on_tpdo,
            self._cob.heartbeat: self._on_heartbeat,
            self._cob.emcy: self._on_emcy,
        }

        self._started = False
        self._state = ValveState.UNKNOWN
        self._spool_actual = math.nan
        self._stamp_s = -math.inf
        self._fault: str | None = None
        self._status = ValveStatus(self._state, self._spool_actual, self._stamp_s)
        self._status_dirty = False
        self._last_heartbeat_s: float | None = None
        self._last_status_s: float | None = None
        self._next_master_s: float | None = None
        self._last_poll_s: float | None = None
        self._valve_nmt: int | None = None
        self.device_type: int | None = None
        self._counters = dict.fromkeys(
            ("frames_tx", "frames_rx", "unknown_frames", "malformed_frames", "emcy_count",
             "bus_errors", "tx_errors", "rx_errors", "faults"), 0)
        self._last_emcy: p.Emcy | None = None
        self._last_bus_error: str | None = None
        self._last_fault: str | None = None

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any], *, bus: can.BusABC | None = None,
                    prefix: str = "valve") -> Cia408Valve:
        """A valve from the ``[valve]`` configuration table (see :func:`settings_from_config`)."""
        return cls(settings_from_config(mapping, prefix), bus=bus)

    # --- Valve interface -----------------------------------------------------------------

    def start(self, now_s: float) -> None:
        """Bring the valve to ACTIVE (blocking; see the module docstring for the sequence).

        Raises DeviceTimeoutError (no answer), DeviceFaultError (SDO abort, fault state that
        a reset does not clear) or DriverError (device type, bus). Call :meth:`poll` within
        ``master_heartbeat_timeout_s`` afterwards: the valve's watchdog is armed on return.
        """
        if self._closed:
            raise DriverError("the valve driver is closed")
        s = self.settings
        self._started = False
        self._present.clear()
        self._start_nmt_state = None
        self._node.emcy.log.clear()
        try:
            self._notifier = can.Notifier(self._bus, self._network.listeners,
                                          timeout=_NOTIFIER_TIMEOUT_S)
        except ValueError as err:
            raise DriverError(f"the valve's CAN bus is already read by a Notifier: {err}"
                              ) from err
        self._network.notifier = self._notifier
        try:
            self._wait_present()
            self._check_device_type()
            self._send_nmt(p.NMT_PRE_OPERATIONAL)
            if s.master_heartbeat_timeout_s > 0.0:
                self._write(s.objects.heartbeat_consumer, 0, "master heartbeat consumer (off)")
            self._leave_enabled_states()
            self._configure()
            self._send_nmt(p.NMT_START)
            for target in (ValveState.DISABLED, ValveState.HOLD, ValveState.ACTIVE):
                self._step(target)
            actual = self._read(s.objects.spool_actual, "spool actual value")
            if s.master_heartbeat_timeout_s > 0.0:
                self._send_checked(self._master_msg, "master heartbeat")
        finally:
            self._stop_notifier()
        self._state = ValveState.ACTIVE
        self._spool_actual = p.raw_to_fraction(actual, self._full_scale)
        self._stamp_s = now_s
        self._fault = None
        self._status_dirty = True
        self._last_heartbeat_s = None
        self._last_status_s = None
        self._next_master_s = None
        self._started = True

    def command(self, u: float, now_s: float) -> None:
        """One setpoint PDO (control word ACTIVE, INT16 setpoint), plus SYNC if configured.

        A non-finite ``u`` sends the safe state instead and latches a fault.
        """
        if not self._started:
            raise DriverError("Cia408Valve.command() before start() (or after stop())")
        if not math.isfinite(u):
            self._latch(f"non-finite valve command {u!r}: sent the safe state (HOLD)")
            self._send_setpoint(p.CONTROL_WORD_HOLD, 0)
            return
        self._send_setpoint(p.CONTROL_WORD_ACTIVE, p.fraction_to_raw(u, self._full_scale))

    def safe(self, now_s: float) -> None:
        """One setpoint PDO with control word HOLD and setpoint 0: spool to the hold setpoint."""
        self._send_setpoint(p.CONTROL_WORD_HOLD, 0)

    def reset_fault(self, now_s: float) -> None:
        """Acknowledge a valve fault: one PDO with control word HOLD + R (a rising edge of bit 3).

        The valve resets only on a rising edge, so when the previous frame already had
        bit 3 set this call sends HOLD with bit 3 clear instead: calls made cycle after
        cycle (a reset pending until its cause clears) alternate, and every second one
        is a new edge. A valve whose fault cause is gone goes to HOLD (or DISABLED); the
        next :meth:`command` re-activates it. An edge clears the driver's latched fault;
        a cause still present is latched again by poll().
        """
        if self._last_control_word & p.CONTROL_WORD_RESET_FAULT:
            self._send_setpoint(p.CONTROL_WORD_HOLD, 0)
            return
        self._send_setpoint(p.CONTROL_WORD_HOLD | p.CONTROL_WORD_RESET_FAULT, 0)
        self._fault = None
        self._status_dirty = True

    def poll(self, now_s: float) -> ValveStatus:
        """Drain received frames (non-blocking), supervise, send the master heartbeat if due."""
        recv = self._bus.recv
        on_frame = self._on_frame
        try:
            for _ in range(_MAX_FRAMES_PER_POLL):
                msg = recv(0.0)
                if msg is None:
                    break
                on_frame(msg, now_s)
        except can.CanError as err:
            self._counters["rx_errors"] += 1
            self._latch(f"CAN receive failed: {err}")
        self._last_poll_s = now_s
        if self._started:
            self._supervise(now_s)
        if self._status_dirty:
            self._status = ValveStatus(self._state, self._spool_actual, self._stamp_s,
                                       self._fault)
            self._status_dirty = False
        return self._status

    def stop(self, now_s: float) -> None:
        """Safe state, then DISABLED, then NMT stop (or pre-operational, ``stop_nmt``)."""
        self.safe(now_s)
        self._send_setpoint(p.CONTROL_WORD_DISABLED, 0)
        self._send(can.Message(arbitration_id=self._cob.nmt, is_extended_id=False,
                               data=p.nmt_payload(_STOP_NMT[self.settings.stop_nmt],
                                                  self.settings.node_id)))
        self._started = False

    def stats(self) -> dict[str, Any]:
        """Counters and the last events, for status and telemetry (not for the hot path)."""
        age = (None if self._last_heartbeat_s is None or self._last_poll_s is None
               else self._last_poll_s - self._last_heartbeat_s)
        return {
            **self._counters,
            "last_emcy": None if self._last_emcy is None else str(self._last_emcy),
            "last_bus_error": self._last_bus_error,
            "last_fault": self._last_fault,
            "fault": self._fault,
            "heartbeat_age_s": age,
            "valve_nmt_state": (None if self._valve_nmt is None
                                else p.NMT_STATE_NAMES.get(self._valve_nmt,
                                                           f"0x{self._valve_nmt:02X}")),
            "state": self._state.value,
            "device_type": self.device_type,
        }

    def _close(self) -> None:
        self._stop_notifier()
        if self._own_bus:
            self._bus.shutdown()

    # --- per-cycle helpers -----------------------------------------------------------------

    def _send_setpoint(self, control_word: int, setpoint_raw: int) -> None:
        self._last_control_word = control_word
        data = self._rpdo_msg.data
        self._cw_struct.pack_into(data, self._cw_offset, control_word)
        self._sp_struct.pack_into(data, self._sp_offset, setpoint_raw)
        self._send(self._rpdo_msg)
        if self.settings.sync:
            self._send(self._sync_msg)

    def _send(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg)
        except can.CanError as err:
            self._counters["tx_errors"] += 1
            self._latch(f"CAN send failed: {err}")
            return
        self._counters["frames_tx"] += 1

    def _latch(self, reason: str) -> None:
        self._counters["faults"] += 1
        self._last_fault = reason
        if self._fault is None:
            self._fault = reason
            self._status_dirty = True

    def _on_frame(self, msg: can.Message, now_s: float) -> None:
        self._counters["frames_rx"] += 1
        if msg.is_error_frame:
            self._counters["bus_errors"] += 1
            text, fatal = p.describe_error_frame(msg.arbitration_id, msg.data)
            self._last_bus_error = text
            if fatal:
                self._latch(text)
            return
        handler = None if msg.is_extended_id or msg.is_remote_frame else self._handlers.get(
            msg.arbitration_id)
        if handler is None:
            self._counters["unknown_frames"] += 1
            return
        handler(msg.data, now_s)

    def _on_tpdo(self, data: bytearray, now_s: float) -> None:
        if len(data) != self._tpdo_layout.size:
            self._counters["malformed_frames"] += 1
            return
        status_word: int = self._sw_struct.unpack_from(data, self._sw_offset)[0]
        state = p.state_from_status_word(status_word)
        if self._actual_field is not None:
            actual_struct, actual_offset = self._actual_field
            raw: int = actual_struct.unpack_from(data, actual_offset)[0]
            self._spool_actual = raw / self._full_scale
        self._state = state
        self._stamp_s = now_s
        self._last_status_s = now_s
        self._status_dirty = True
        if state.is_fault and self._started and self._fault is None:
            self._latch(f"valve in {state.name} (status word 0x{status_word:04X})")

    def _on_heartbeat(self, data: bytearray, now_s: float) -> None:
        if len(data) != 1:
            self._counters["malformed_frames"] += 1
            return
        nmt_state = data[0] & 0x7F
        self._valve_nmt = nmt_state
        self._last_heartbeat_s = now_s
        if not self._started or nmt_state == p.NMT_STATE_OPERATIONAL or self._fault is not None:
            return
        if nmt_state == p.NMT_STATE_BOOTUP:
            self._latch("valve rebooted (boot-up message)")
        else:
            name = p.NMT_STATE_NAMES.get(nmt_state, "unknown")
            self._latch(f"valve left NMT operational: heartbeat 0x{nmt_state:02X} ({name})")

    def _on_emcy(self, data: bytearray, now_s: float) -> None:
        try:
            emcy = p.decode_emcy(data)
        except ProtocolError:
            self._counters["malformed_frames"] += 1
            return
        if emcy.is_error_reset:
            return
        self._last_emcy = emcy
        self._counters["emcy_count"] += 1
        self._latch(f"valve {emcy}")

    def _supervise(self, now_s: float) -> None:
        s = self.settings
        if self._last_heartbeat_s is None:
            self._last_heartbeat_s = now_s
        elif (s.heartbeat_timeout_s > 0.0
              and now_s - self._last_heartbeat_s > s.heartbeat_timeout_s + _EPS_S
              and self._fault is None):
            self._latch(f"valve heartbeat lost for {now_s - self._last_heartbeat_s:.2f} s")
        if self._last_status_s is None:
            self._last_status_s = now_s
        elif (s.status_timeout_s > 0.0
              and now_s - self._last_status_s > s.status_timeout_s + _EPS_S
              and self._fault is None):
            self._latch(f"valve status (TPDO) missing for {now_s - self._last_status_s:.2f} s")
        period_s = s.master_heartbeat_period_s
        if period_s > 0.0:
            due = self._next_master_s
            if due is None or now_s + _EPS_S >= due:
                self._send(self._master_msg)
                following = now_s + period_s if due is None else due + period_s
                self._next_master_s = following if following > now_s + _EPS_S else (
                    now_s + period_s)

    # --- start() helpers -------------------------------------------------------------------

    def _on_start_heartbeat(self, nmt_state: int) -> None:
        self._start_nmt_state = nmt_state
        self._present.set()

    def _wait_present(self) -> None:
        s = self.settings
        deadline = time.monotonic() + s.boot_timeout_s
        while not self._present.is_set():
            try:
                self._node.sdo.upload(s.objects.device_type.index, s.objects.device_type.subindex)
                return
            except SdoAbortedError:
                return
            except SdoCommunicationError:
                pass
            except can.CanError as err:
                raise DriverError(f"CAN error while looking for valve node {s.node_id}: {err}"
                                  ) from err
            if time.monotonic() >= deadline:
                raise DeviceTimeoutError(
                    f"valve node {s.node_id}: no boot-up, heartbeat or SDO answer within "
                    f"{s.boot_timeout_s} s on {self._bus.channel_info}")
        if self._start_nmt_state == p.NMT_STATE_STOPPED:
            self._send_nmt(p.NMT_PRE_OPERATIONAL)

    def _check_device_type(self) -> None:
        s = self.settings
        value = self._read(s.objects.device_type, "device type")
        self.device_type = value
        profile = value & 0xFFFF
        if profile == s.device_profile:
            return
        message = (f"valve node {s.node_id} reports device type 0x{value:08X} (profile "
                   f"{profile}), expected CiA {s.device_profile}")
        if s.expect_device_type:
            raise DriverError(message + "; check valve.node_id, or set "
                                        "valve.expect_device_type = false")
        logger.warning("%s; going on (valve.expect_device_type = false)", message)

    def _leave_enabled_states(self) -> None:
        """From any state to DISABLED or INIT with a clean fault, before configuring."""
        o = self.settings.objects
        state, _ = self._wait_state(lambda st: st is not ValveState.NOT_READY, "ready",
                                    "after power-up")
        if state in (ValveState.HOLD, ValveState.ACTIVE):
            self._write(o.control_word, p.CONTROL_WORD_DISABLED, "control word")
            self._wait_state(lambda st: st is ValveState.DISABLED or st.is_fault, "DISABLED",
                             "after control word 0x0001")
            state = self._state_now()
        if state.is_fault:
            self._write(o.control_word, p.CONTROL_WORD_DISABLED, "control word")
            self._write(o.control_word, p.CONTROL_WORD_DISABLED | p.CONTROL_WORD_RESET_FAULT,
                        "control word (fault reset)")
            try:
                self._wait_state(lambda st: not st.is_fault, "a non-fault state",
                                 "after a fault reset (control word 0x0009)")
            except DeviceTimeoutError as err:
                state, word = self._status_word()
                raise DeviceFaultError(
                    f"valve node {self.settings.node_id} stays in {state.name} after a fault "
                    f"reset (status word 0x{word:04X}){self._emcy_note()}") from err
            self._write(o.control_word, p.CONTROL_WORD_DISABLED, "control word")

    def _configure(self) -> None:
        s = self.settings
        o = s.objects
        self._write(o.device_mode, p.DEVICE_MODE_BUS_SETPOINT, "device mode (setpoint from bus)")
        self._write(o.control_mode, s.control_mode, "control mode")
        self._write(o.spool_setpoint, 0, "spool setpoint")
        if s.centre_hold_setpoint:
            self._write(o.hold_setpoint, 0, "hold setpoint")
        self._write(o.heartbeat_producer, _ms(s.valve_heartbeat_period_s),
                    "heartbeat producer time")
        rpdo_comm = o.rpdo_communication + s.rpdo_number - 1
        tpdo_comm = o.tpdo_communication + s.tpdo_number - 1
        if s.configure_pdos:
            self._configure_pdo(rpdo_comm, o.rpdo_mapping + s.rpdo_number - 1, self._cob.rpdo,
                                self._rpdo_layout, p.TRANSMISSION_EVENT_PROFILE,
                                _ms(s.rpdo_timeout_s), "RPDO")
            if s.sync:
                self._configure_pdo(tpdo_comm, o.tpdo_mapping + s.tpdo_number - 1,
                                    self._cob.tpdo, self._tpdo_layout,
                                    p.TRANSMISSION_SYNC_EVERY, None, "TPDO")
            else:
                self._configure_pdo(tpdo_comm, o.tpdo_mapping + s.tpdo_number - 1,
                                    self._cob.tpdo, self._tpdo_layout,
                                    p.TRANSMISSION_EVENT_PROFILE,
                                    _ms(s.tpdo_event_period_s), "TPDO")
        else:
            self._write(p.ObjectRef(rpdo_comm, p.PDO_EVENT_TIMER_SUB), _ms(s.rpdo_timeout_s),
                        "RPDO timeout (event timer)")
        if s.master_heartbeat_timeout_s > 0.0:
            self._write(o.heartbeat_consumer,
                        (s.master_node_id << 16) | _ms(s.master_heartbeat_timeout_s),
                        "master heartbeat consumer time")

    def _configure_pdo(self, comm: int, mapping: int, cob_id: int, layout: p.PdoLayout,
                       transmission_type: int, event_ms: int | None, what: str) -> None:
        """CiA 301 order: invalidate, clear the map, write entries, count, parameters, validate."""
        self._write(p.ObjectRef(comm, p.PDO_COB_ID_SUB), cob_id | p.PDO_COB_ID_INVALID,
                    f"{what} COB-ID (invalid while mapping)")
        self._write(p.ObjectRef(mapping, 0), 0, f"{what} mapping count")
        for sub, entry in enumerate(layout.entries, start=1):
            self._write(p.ObjectRef(mapping, sub), entry.encode(), f"{what} mapping entry")
        self._write(p.ObjectRef(mapping, 0), len(layout.entries), f"{what} mapping count")
        self._write(p.ObjectRef(comm, p.PDO_TRANSMISSION_TYPE_SUB), transmission_type,
                    f"{what} transmission type")
        if event_ms is not None:
            self._write(p.ObjectRef(comm, p.PDO_EVENT_TIMER_SUB), event_ms,
                        f"{what} event timer" if what == "TPDO" else "RPDO timeout (event timer)")
        self._write(p.ObjectRef(comm, p.PDO_COB_ID_SUB), cob_id, f"{what} COB-ID")

    def _step(self, target: ValveState) -> None:
        """Write the control word asking for ``target`` and wait until the valve is there."""
        word = p.CONTROL_WORD_BY_STATE[target]
        self._write(self.settings.objects.control_word, word, "control word")

        def reached(state: ValveState) -> bool:
            return state is target

        self._wait_state(reached, target.name, f"after control word 0x{word:04X}",
                         fail_on_fault=True)

    def _wait_state(self, accept: Callable[[ValveState], bool], wanted: str, context: str,
                    fail_on_fault: bool = False) -> tuple[ValveState, int]:
        """Re-read the status word until ``accept`` holds; a fault ends it early if asked."""
        s = self.settings
        deadline = time.monotonic() + s.state_timeout_s
        while True:
            state, word = self._status_word()
            if accept(state):
                return state, word
            if fail_on_fault and state.is_fault:
                raise DeviceFaultError(
                    f"valve node {s.node_id} went to {state.name} {context} (status word "
                    f"0x{word:04X}){self._emcy_note()}")
            if time.monotonic() >= deadline:
                raise DeviceTimeoutError(
                    f"valve node {s.node_id} did not reach {wanted} within {s.state_timeout_s} s "
                    f"{context}: status word 0x{word:04X} ({state.name})")
            time.sleep(_STATE_RECHECK_S)

    def _status_word(self) -> tuple[ValveState, int]:
        word = self._read(self.settings.objects.status_word, "status word")
        return p.state_from_status_word(word), word

    def _state_now(self) -> ValveState:
        return self._status_word()[0]

    def _emcy_note(self) -> str:
        """What the valve said about its fault: the last EMCY, else its error objects."""
        if self._node.emcy.log:
            emcy = self._node.emcy.log[-1]
            return f"; last {p.Emcy(emcy.code, emcy.register, bytes(emcy.data))}"
        o = self.settings.objects
        notes = []
        try:
            if self._od.get_variable(o.error_history.index, o.error_history.subindex):
                code = self._read(o.error_history, "newest error") & 0xFFFF
                notes.append(f"last error 0x{code:04X} ({p.describe_emcy_code(code)})")
            if self._od.get_variable(o.error_register.index, o.error_register.subindex):
                register = self._read(o.error_register, "error register")
                notes.append(f"error register 0x{register:02X}")
        except DriverError as err:
            notes.append(f"error objects unreadable: {err}")
        return "; " + ", ".join(notes) if notes else ""

    def _send_nmt(self, command: int) -> None:
        msg = can.Message(arbitration_id=self._cob.nmt, is_extended_id=False,
                          data=p.nmt_payload(command, self.settings.node_id))
        self._send_checked(msg, f"NMT command 0x{command:02X}")

    def _send_checked(self, msg: can.Message, what: str) -> None:
        try:
            self._bus.send(msg)
        except can.CanError as err:
            raise DriverError(f"CAN send of the {what} failed: {err}") from err
        self._counters["frames_tx"] += 1

    def _read(self, ref: p.ObjectRef, what: str) -> int:
        node_id = self.settings.node_id
        try:
            data = self._node.sdo.upload(ref.index, ref.subindex)
        except SdoCommunicationError as err:
            raise DeviceTimeoutError(f"valve node {node_id}: no SDO answer reading {ref} ({what}) "
                                     f"within {self.settings.sdo_timeout_s} s: {err}") from err
        except SdoAbortedError as err:
            raise DeviceFaultError(f"valve node {node_id} refused the SDO read of {ref} "
                                   f"({what}): {err}") from err
        except can.CanError as err:
            raise DriverError(f"CAN error reading {ref} ({what}): {err}") from err
        value = self._variable(ref, "eds").decode_raw(data)
        if not isinstance(value, int):
            raise ProtocolError(f"valve node {node_id}: {ref} ({what}) is not an integer: "
                                f"{data.hex()}")
        return value

    def _write(self, ref: p.ObjectRef, value: int, what: str) -> None:
        node_id = self.settings.node_id
        var = self._variable(ref, "eds")
        try:
            data = var.encode_raw(value)
            self._node.sdo.download(ref.index, ref.subindex, data)
        except SdoCommunicationError as err:
            raise DeviceTimeoutError(f"valve node {node_id}: no SDO answer writing {ref} ({what}) "
                                     f"within {self.settings.sdo_timeout_s} s: {err}") from err
        except SdoAbortedError as err:
            raise DeviceFaultError(f"valve node {node_id} refused the SDO write {ref} ({what}) "
                                   f"= {value}: {err}") from err
        except can.CanError as err:
            raise DriverError(f"CAN error writing {ref} ({what}): {err}") from err
        except (ValueError, OverflowError) as err:
            raise DriverError(f"{ref} ({what}): cannot encode {value}: {err}") from err

    def _stop_notifier(self) -> None:
        notifier = self._notifier
        if notifier is None:
            return
        self._notifier = None
        self._network.notifier = None
        notifier.stop(timeout=1.0)

    def _variable(self, ref: p.ObjectRef, key: str) -> Any:
        var = self._od.get_variable(ref.index, ref.subindex)
        if var is None:
            raise DriverConfigError(f"valve.{key}", f"object {ref} is not in {self._eds}")
        return var

    def _layout(self, key: str, refs: tuple[p.ObjectRef, ...]) -> p.PdoLayout:
        entries = []
        codes = []
        for ref in refs:
            var = self._variable(ref, key)
            code = p.STRUCT_CODE_BY_DATA_TYPE.get(var.data_type)
            if code is None:
                raise DriverConfigError(f"valve.{key}", f"{ref} has a type a PDO here cannot "
                                                       f"carry (data type {var.data_type})")
            entries.append(p.PdoEntry(ref, len(var)))
            codes.append(code)
        try:
            return p.PdoLayout(tuple(entries), tuple(codes))
        except ValueError as err:
            raise DriverConfigError(f"valve.{key}", str(err)) from err


__all__ = ["Cia408Settings", "Cia408Valve", "settings_from_config"]

