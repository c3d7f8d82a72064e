"""A CiA 408 servo valve as a CANopen node: what the host driver talks to when there is no valve.

The emulator is a device on its own python-can bus, built on canopen's
:class:`~canopen.LocalNode` for the object dictionary (the shipped EDS file) and the SDO
server; everything with timing it does itself, so that it can run in lock-step:

- NMT slave with boot-up message and heartbeat producer (0x1017);
- the CiA 408 device state machine driven by the control word 0x6040 (SDO or RPDO), fault
  reset on a rising edge of bit 3, status word 0x6041;
- RPDOs and TPDOs from the communication / mapping objects 0x1400-0x1BFF: an RPDO takes
  effect on reception whatever its transmission type (a synchronous RPDO is not held
  back to the next SYNC); TPDOs go on SYNC for transmission types 1-240 (type 0: on SYNC
  when changed), on their event timer or on change for 254/255; a PDO must have exactly
  its mapped length, else it is dropped with EMCY 0x8210 / 0x8220;
- EMCY (COB-ID 0x1014) on entering a fault, error register 0x1001, error reset EMCY;
- its own fail-safe, independent of the host: the deadline of each RPDO (event timer
  0x1400+n sub 5, CiA 301 "RPDO timeout", EMCY 0x8250) and the master heartbeat
  (consumer time 0x1016, EMCY 0x8130) drive it to FAULT_REACTION and then to its fault
  reaction state with the spool centred, so a killed daemon cannot leave the cylinder
  moving.

canopen's :class:`~canopen.nmt.NmtSlave` sends heartbeats from a ``send_periodic`` thread;
that timer is detached here and the heartbeat is produced by :meth:`service` instead,
which keeps lock-step runs bit-for-bit repeatable.

Two ways to run, one code path: :meth:`Cia408ValveEmulator.service` (lock-step: drain
the bus with non-blocking receives, then periodic duties at the given time), or
:meth:`~Cia408ValveEmulator.threaded` / :meth:`~Cia408ValveEmulator.start_thread`, a
thread calling the same code on a monotonic clock (for a driver's blocking ``start()``
in-process, or a separate process on socketcan: ``python -m
drivers.emulators.cia408_valve --interface socketcan --channel vcan0``). On each switch
between the two the emulator's timers are shifted onto the new time base, so elapsed
time in one does not count in the other.
"""

from __future__ import annotations

import argparse
import functools
import math
import signal
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import can
import canopen
from canopen import LocalNode, SdoAbortedError
from canopen.objectdictionary import ODVariable

from asmcd.errors import SimulationError
from drivers import cia408_protocol as p
from drivers.base import ValveState
from drivers.errors import DriverError

DEFAULT_EDS_PATH = p.DEFAULT_EDS_PATH

NMT_INITIALISING = 0x00
_EPS_S = 1e-9
_MAX_FRAMES_PER_SERVICE = 4096

ABORT_DEVICE_STATE = 0x08000022
ABORT_NO_DATA = 0x08000024
ABORT_VALUE_RANGE = 0x06090030
ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_LENGTH = 0x06040042

_CONDITION_RPDO = "rpdo timeout"
_CONDITION_MASTER = "master heartbeat lost"
_CONDITION_DEVICE = "device fault"


@dataclass
class _RxPdo:
    number: int
    cob_id: int
    layout: p.PdoLayout
    deadline_s: float
    last_rx_s: float | None = None


@dataclass
class _TxPdo:
    number: int
    cob_id: int
    layout: p.PdoLayout
    transmission_type: int
    event_s: float
    getters: tuple[Callable[[], int | float], ...]
    sync_count: int = 0
    next_s: float = 0.0
    last_data: bytes = b""


@dataclass
class EmulatorStats:
    """Counters of what the emulator received and did (for tests and the demo)."""

    frames_rx: int = 0
    frames_tx: int = 0
    unknown_frames: int = 0
    malformed_frames: int = 0
    ignored_frames: int = 0
    rpdo_count: int = 0
    sync_count: int = 0
    invalid_control_words: int = 0
    refused_resets: int = 0
    last_error: str | None = None
    emcy_log: list[p.Emcy] = field(default_factory=list)


@functools.lru_cache(maxsize=16)
def _object_dictionary(eds: str, node_id: int) -> canopen.ObjectDictionary:
    """The parsed EDS, shared by emulators of one node id (they only read it)."""
    return canopen.import_od(eds, node_id)


class _ValveNode(LocalNode):
    """canopen's LocalNode without its heartbeat thread (heartbeats come from service())."""

    def __init__(self, node_id: int, eds: str | Path,
                 on_read: Callable[..., int | None], on_write: Callable[..., None]) -> None:
        super().__init__(node_id, _object_dictionary(str(eds), node_id))
        self._write_callbacks.remove(self.nmt.on_write)
        self._read_callbacks.append(on_read)
        self._write_callbacks.append(on_write)


class Cia408ValveEmulator:
    """A CiA 408 valve node on ``bus`` (see the module docstring for what it implements).

    ``spool_actual_source`` returns the plant's normalised spool position for 0x6301.01
    (default: the ideal spool, equal to :attr:`spool_setpoint`). ``fault_reaction_state``
    (FAULT_HOLD or FAULT_DISABLED) is where FAULT_REACTION ends after
    ``fault_reaction_s``; the spool is centred in both with the default hold setpoint 0.
    ``boot_delay_s`` delays the boot-up message after the first service.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int = 32,
        *,
        eds: str | Path = DEFAULT_EDS_PATH,
        spool_actual_source: Callable[[], float] | None = None,
        device_type: int | None = None,
        fault_reaction_state: ValveState = ValveState.FAULT_HOLD,
        fault_reaction_s: float = 0.0,
        boot_delay_s: float = 0.0,
        objects: p.Cia408Objects = p.DEFAULT_OBJECTS,
        own_bus: bool = False,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} outside 1..127")
        if fault_reaction_state not in (ValveState.FAULT_HOLD, ValveState.FAULT_DISABLED):
            raise ValueError("fault_reaction_state must be FAULT_HOLD or FAULT_DISABLED")
        self.node_id = node_id
        self.objects = objects
        self.fault_reaction_state: ValveState = fault_reaction_state
        self.fault_reaction_s = fault_reaction_s
        self.boot_delay_s = boot_delay_s
        self.spool_actual_source: Callable[[], float] = (
            spool_actual_source if spool_actual_source is not None
            else lambda: self.spool_setpoint)
        self.stats = EmulatorStats()
        #: Fault-injection switches (see also raise_fault, refuse_sdo).
        self.heartbeats_enabled = True
        self.tpdo_enabled = True

        self._bus = bus
        self._own_bus = own_bus
        self._lock = threading.RLock()
        self._node = _ValveNode(node_id, eds, self._on_sdo_read, self._on_sdo_write)
        self._od = self._node.object_dictionary
        self._network = canopen.Network(bus)
        self._network.add_node(self._node)
        self._sdo_request: Callable[[int, bytearray, float], None] = self._node.sdo.on_request
        self._cob = p.CobIds.for_node(node_id)
        default_type = self._default(objects.device_type)
        self.device_type = default_type if device_type is None else device_type
        self._sdo_refusal: tuple[int, frozenset[p.ObjectRef] | None] | None = None

        self._now_s: float | None = None
        self._time_base_changed = False
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self._thread_error: BaseException | None = None

        self._conditions: set[str] = set()
        self._device_fault_code = p.EMCY_DEVICE_HARDWARE
        self._error_history: list[int] = []
        # Device, NMT and timer state; every value is (re)set by _power_on().
        self._nmt = NMT_INITIALISING
        self._state = ValveState.NOT_READY
        self._boot_pending = True
        self._boot_at_s = 0.0
        self._fault_since_s = 0.0
        self._fault_target: ValveState = fault_reaction_state
        self._error_register = 0
        self._heartbeat_s = 0.0
        self._next_heartbeat_s = 0.0
        self._consumer_cob = -1
        self._consumer_time_s = 0.0
        self._last_master_s: float | None = None
        self._emcy_cob: int | None = None
        self._rpdos: list[_RxPdo] = []
        self._tpdos: list[_TxPdo] = []
        self._rpdo_by_cob: dict[int, _RxPdo] = {}
        self._pdo_dirty = True
        self._control_word = 0
        self._setpoint_raw = 0
        self._device_mode = p.DEVICE_MODE_BUS_SETPOINT
        self._control_mode = p.CONTROL_MODE_SPOOL_CLOSED_LOOP
        self._hold_raw = 0
        self._upper_raw = p.FULL_SCALE
        self._lower_raw = -p.FULL_SCALE
        self._full_scale = p.FULL_SCALE
        self._power_on()

    # --- public view ---------------------------------------------------------------------

    @property
    def state(self) -> ValveState:
        """The CiA 408 device state."""
        return self._state

    @property
    def nmt_state(self) -> int:
        """The NMT state byte as in the heartbeat (0x00 before boot-up)."""
        return self._nmt

    @property
    def control_word(self) -> int:
        return self._control_word

    @property
    def setpoint_raw(self) -> int:
        """0x6300.01 as last written, before the setpoint limits."""
        return self._setpoint_raw

    @property
    def status_word(self) -> int:
        return p.status_word_for(self._state, self._status_extra_bits())

    @property
    def conditions(self) -> frozenset[str]:
        """Fault causes still present (a fault reset is refused while any is)."""
        return frozenset(self._conditions)

    @property
    def spool_setpoint(self) -> float:
        """What the plant's valve input should be now (normalised, +1 = +100 %).

        The bus setpoint (limited by 0x6320 / 0x6321) in ACTIVE with device mode 1, the hold
        setpoint 0x6314 in HOLD and FAULT_HOLD, 0 (spool centred) in every other state.
        """
        state = self._state
        if state is ValveState.ACTIVE:
            if self._device_mode != p.DEVICE_MODE_BUS_SETPOINT:
                return 0.0
            return p.raw_to_fraction(self._limited_setpoint_raw(), self._full_scale)
        if state is ValveState.HOLD or state is ValveState.FAULT_HOLD:
            return p.raw_to_fraction(self._hold_raw, self._full_scale)
        return 0.0

    # --- fault injection -----------------------------------------------------------------

    def stop_heartbeats(self) -> None:
        self.heartbeats_enabled = False

    def resume_heartbeats(self) -> None:
        self.heartbeats_enabled = True

    def go_silent(self, silent: bool = True) -> None:
        """Stop (or resume) sending TPDOs; heartbeat and SDO go on."""
        self.tpdo_enabled = not silent

    def raise_fault(self, code: int = p.EMCY_DEVICE_HARDWARE, *, latched: bool = False,
                    reaction_state: ValveState | None = None, now_s: float | None = None) -> None:
        """A device fault now: EMCY ``code``, FAULT_REACTION, then the reaction state.

        ``latched`` keeps the cause present (a reset is refused) until :meth:`clear_fault`.
        """
        with self._lock:
            if latched:
                self._device_fault_code = code
            self._enter_fault(code, _CONDITION_DEVICE if latched else None,
                              self._time(now_s), reaction_state)

    def clear_fault(self) -> None:
        """Remove a latched device fault cause (the fault itself still needs a reset)."""
        with self._lock:
            self._conditions.discard(_CONDITION_DEVICE)

    def refuse_sdo(self, abort_code: int = ABORT_DEVICE_STATE,
                   objects: set[p.ObjectRef] | None = None) -> None:
        """Answer SDO requests (all, or those to ``objects``) with an abort."""
        with self._lock:
            self._sdo_refusal = (abort_code, None if objects is None else frozenset(objects))

    def accept_sdo(self) -> None:
        with self._lock:
            self._sdo_refusal = None

    def power_cycle(self) -> None:
        """Switch off and on: NOT_READY, boot-up again at the next service (OD defaults)."""
        with self._lock:
            self._power_on()

    # --- running -------------------------------------------------------------------------

    def service(self, now_s: float) -> None:
        """Process every pending frame, then the periodic duties due at ``now_s`` (lock-step)."""
        if self._thread is not None:
            raise DriverError("the emulator runs in thread mode; call stop_thread() first")
        with self._lock:
            self._service(now_s)

    def start_thread(self, clock: Callable[[], float] = time.monotonic,
                     tick_s: float = 0.002) -> None:
        """Run :meth:`service` on a thread against ``clock`` until :meth:`stop_thread`."""
        if self._thread is not None:
            raise DriverError("the emulator thread is already running")
        self._stop_thread.clear()
        self._thread_error = None
        self._time_base_changed = self._now_s is not None
        self._thread = threading.Thread(target=self._run, args=(clock, tick_s), daemon=True,
                                        name=f"cia408-emulator-{self.node_id}")
        self._thread.start()

    def stop_thread(self, timeout_s: float = 2.0) -> None:
        """Stop the thread; the next :meth:`service` call starts a new time base."""
        thread = self._thread
        if thread is None:
            return
        self._stop_thread.set()
        thread.join(timeout_s)
        if thread.is_alive():
            raise DriverError(f"the emulator thread did not stop within {timeout_s} s")
        self._thread = None
        self._time_base_changed = True
        if self._thread_error is not None:
            raise DriverError("the emulator thread failed") from self._thread_error

    @contextmanager
    def threaded(self, clock: Callable[[], float] = time.monotonic,
                 tick_s: float = 0.002) -> Iterator[Cia408ValveEmulator]:
        """``with emulator.threaded(): driver.start(now)`` then step it with :meth:`service`."""
        self.start_thread(clock, tick_s)
        try:
            yield self
        finally:
            self.stop_thread()

    def close(self) -> None:
        """Stop the thread; shut the bus down if the emulator opened it."""
        self.stop_thread()
        if self._own_bus:
            self._bus.shutdown()

    def __enter__(self) -> Cia408ValveEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, clock: Callable[[], float], tick_s: float) -> None:
        try:
            with self._lock:
                self._service(clock())
            while not self._stop_thread.is_set():
                msg = self._bus.recv(tick_s)
                with self._lock:
                    now_s = clock()
                    self._begin(now_s)
                    if msg is not None:
                        self._handle(msg, now_s)
                    self._service(now_s)
        except BaseException as err:
            self._thread_error = err

    # --- time ----------------------------------------------------------------------------

    def _time(self, now_s: float | None) -> float:
        if now_s is not None:
            return now_s
        return self._now_s if self._now_s is not None else 0.0

    def _begin(self, now_s: float) -> None:
        last = self._now_s
        if last is None:
            self._now_s = now_s
            self._boot_at_s = now_s + self.boot_delay_s
            return
        if self._time_base_changed:
            self._shift_times(now_s - last)
            self._time_base_changed = False
        elif now_s < last:
            raise DriverError(f"emulator time went backwards: {now_s} after {last}")
        self._now_s = now_s

    def _shift_times(self, delta_s: float) -> None:
        self._boot_at_s += delta_s
        self._next_heartbeat_s += delta_s
        self._fault_since_s += delta_s
        if self._last_master_s is not None:
            self._last_master_s += delta_s
        for rx in self._rpdos:
            if rx.last_rx_s is not None:
                rx.last_rx_s += delta_s
        for tx in self._tpdos:
            tx.next_s += delta_s

    def _service(self, now_s: float) -> None:
        self._begin(now_s)
        if self._boot_pending and now_s + _EPS_S >= self._boot_at_s:
            self._boot(now_s)
        recv = self._bus.recv
        for _ in range(_MAX_FRAMES_PER_SERVICE):
            msg = recv(0.0)
            if msg is None:
                break
            self._handle(msg, now_s)
        self._duties(now_s)

    def _duties(self, now_s: float) -> None:
        if self._nmt == NMT_INITIALISING:
            if self._boot_pending and now_s + _EPS_S >= self._boot_at_s:
                self._boot(now_s)
            return
        if self._pdo_dirty:
            self._rebuild_pdos()
        if (self._state is ValveState.FAULT_REACTION
                and now_s + _EPS_S >= self._fault_since_s + self.fault_reaction_s):
            self._state = self._fault_target
        if self._nmt == p.NMT_STATE_OPERATIONAL:
            for rx in self._rpdos:
                if (rx.last_rx_s is not None and rx.deadline_s > 0.0
                        and now_s - rx.last_rx_s > rx.deadline_s + _EPS_S):
                    rx.last_rx_s = None
                    self._enter_fault(p.EMCY_RPDO_TIMEOUT, _CONDITION_RPDO, now_s)
            if self.tpdo_enabled:
                for tx in self._tpdos:
                    if tx.transmission_type >= 254:
                        self._event_tpdo(tx, now_s)
        if (self._last_master_s is not None and self._consumer_time_s > 0.0
                and self._nmt != p.NMT_STATE_STOPPED
                and now_s - self._last_master_s > self._consumer_time_s + _EPS_S):
            self._last_master_s = None
            self._enter_fault(p.EMCY_HEARTBEAT, _CONDITION_MASTER, now_s)
        if (self.heartbeats_enabled and self._heartbeat_s > 0.0
                and now_s + _EPS_S >= self._next_heartbeat_s):
            self._send(self._cob.heartbeat, p.heartbeat_payload(self._nmt))
            self._next_heartbeat_s = _next_due(self._next_heartbeat_s, self._heartbeat_s, now_s)

    # --- power, boot, NMT ------------------------------------------------------------------

    def _power_on(self) -> None:
        self._node.data_store.clear()
        self._load_communication_defaults()
        self._load_application_defaults()
        self._nmt = NMT_INITIALISING
        self._state = ValveState.NOT_READY
        self._conditions.intersection_update({_CONDITION_DEVICE})
        self._boot_pending = True
        self._boot_at_s = (self._now_s + self.boot_delay_s) if self._now_s is not None else 0.0
        self._fault_since_s = 0.0
        self._fault_target = self.fault_reaction_state
        self._error_register = 0

    def _load_communication_defaults(self) -> None:
        o = self.objects
        self._heartbeat_s = self._default(o.heartbeat_producer) / 1000.0
        self._next_heartbeat_s = 0.0
        self._set_consumer(self._default(o.heartbeat_consumer))
        emcy_cob = self._default_or(p.ObjectRef(0x1014), 0x80 + self.node_id)
        self._emcy_cob = None if emcy_cob & p.PDO_COB_ID_INVALID else emcy_cob & 0x7FF
        self._rpdos = []
        self._tpdos = []
        self._rpdo_by_cob = {}
        self._pdo_dirty = True

    def _load_application_defaults(self) -> None:
        o = self.objects
        self._control_word = self._default(o.control_word)
        self._setpoint_raw = self._default(o.spool_setpoint)
        self._device_mode = self._default(o.device_mode)
        self._control_mode = self._default(o.control_mode)
        self._hold_raw = self._default_or(o.hold_setpoint, 0)
        self._upper_raw = self._default_or(o.setpoint_upper_limit, p.FULL_SCALE)
        self._lower_raw = self._default_or(o.setpoint_lower_limit, -p.FULL_SCALE)
        self._full_scale = self._default_or(o.reference_value, p.FULL_SCALE) or p.FULL_SCALE

    def _boot(self, now_s: float) -> None:
        self._boot_pending = False
        self._nmt = p.NMT_STATE_PRE_OPERATIONAL
        if self._state is ValveState.NOT_READY:
            self._state = ValveState.INIT
        self._send(self._cob.heartbeat, p.heartbeat_payload(p.NMT_STATE_BOOTUP))
        self._next_heartbeat_s = now_s + self._heartbeat_s
        if _CONDITION_DEVICE in self._conditions:
            self._enter_fault(self._device_fault_code, _CONDITION_DEVICE, now_s)

    def _on_nmt(self, data: bytes | bytearray, now_s: float) -> None:
        if len(data) != 2:
            self._malformed(f"NMT frame of {len(data)} bytes")
            return
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            self.stats.ignored_frames += 1
            return
        if command == p.NMT_START:
            self._set_nmt(p.NMT_STATE_OPERATIONAL)
        elif command == p.NMT_STOP:
            self._set_nmt(p.NMT_STATE_STOPPED)
        elif command == p.NMT_PRE_OPERATIONAL:
            self._set_nmt(p.NMT_STATE_PRE_OPERATIONAL)
        elif command == p.NMT_RESET_NODE:
            self._power_on()
            self._boot_at_s = now_s
        elif command == p.NMT_RESET_COMMUNICATION:
            for index in [i for i in self._node.data_store if i < 0x2000]:
                del self._node.data_store[index]
            self._load_communication_defaults()
            self._conditions.difference_update({_CONDITION_RPDO, _CONDITION_MASTER})
            self._nmt = NMT_INITIALISING
            self._boot_pending = True
            self._boot_at_s = now_s
        else:
            self._malformed(f"unknown NMT command 0x{command:02X}")

    def _set_nmt(self, nmt_state: int) -> None:
        if nmt_state != p.NMT_STATE_OPERATIONAL:
            for rx in self._rpdos:
                rx.last_rx_s = None
            self._conditions.discard(_CONDITION_RPDO)
        self._nmt = nmt_state

    # --- frames ------------------------------------------------------------------------------

    def _handle(self, msg: can.Message, now_s: float) -> None:
        self.stats.frames_rx += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.stats.ignored_frames += 1
            return
        if self._nmt == NMT_INITIALISING:
            self.stats.ignored_frames += 1
            return
        if self._pdo_dirty:
            self._rebuild_pdos()
        can_id = msg.arbitration_id
        data = msg.data
        if can_id == self._cob.nmt:
            self._on_nmt(data, now_s)
        elif can_id == self._cob.sync:
            self._on_sync(data, now_s)
        elif can_id == self._cob.sdo_rx:
            self._on_sdo(can_id, data, now_s)
        elif can_id == self._consumer_cob:
            self._on_master_heartbeat(data, now_s)
        else:
            rx = self._rpdo_by_cob.get(can_id)
            if rx is not None:
                self._on_rpdo(rx, data, now_s)
            else:
                self.stats.unknown_frames += 1

    def _on_sdo(self, can_id: int, data: bytes | bytearray, now_s: float) -> None:
        if self._nmt == p.NMT_STATE_STOPPED:
            self.stats.ignored_frames += 1
            return
        if len(data) != 8:
            self._malformed(f"SDO request of {len(data)} bytes")
            return
        try:
            self._sdo_request(can_id, bytearray(data), now_s)
        except (struct.error, TypeError, ValueError, KeyError, AttributeError) as err:
            # canopen's SDO server fails on some malformed sequences (e.g. a segment
            # without an initiate); the request is dropped like a real server would.
            self._malformed(f"SDO request {bytes(data).hex()}: {err!r}")

    def _on_master_heartbeat(self, data: bytes | bytearray, now_s: float) -> None:
        if len(data) != 1:
            self._malformed(f"master heartbeat of {len(data)} bytes")
            return
        self._last_master_s = now_s
        self._conditions.discard(_CONDITION_MASTER)

    def _on_sync(self, data: bytes | bytearray, now_s: float) -> None:
        if len(data) > 1:
            self._malformed(f"SYNC of {len(data)} bytes")
            return
        self.stats.sync_count += 1
        if self._nmt != p.NMT_STATE_OPERATIONAL or not self.tpdo_enabled:
            return
        for tx in self._tpdos:
            kind = tx.transmission_type
            if 1 <= kind <= 240:
                tx.sync_count += 1
                if tx.sync_count >= kind:
                    tx.sync_count = 0
                    self._send_tpdo(tx, self._tpdo_data(tx))
            elif kind == 0:
                payload = self._tpdo_data(tx)
                if payload != tx.last_data:
                    self._send_tpdo(tx, payload)

    def _on_rpdo(self, rx: _RxPdo, data: bytes | bytearray, now_s: float) -> None:
        if self._nmt != p.NMT_STATE_OPERATIONAL:
            self.stats.ignored_frames += 1
            return
        size = rx.layout.size
        if len(data) != size:
            self._malformed(f"RPDO{rx.number} of {len(data)} bytes, mapped {size}")
            code = p.EMCY_PDO_LENGTH if len(data) < size else p.EMCY_PDO_LENGTH_EXCEEDED
            self._send_emcy(p.Emcy(code, self._error_register | p.error_register_for(code)))
            return
        values = rx.layout.packer.unpack(bytes(data))
        rx.last_rx_s = now_s
        self._conditions.discard(_CONDITION_RPDO)
        self.stats.rpdo_count += 1
        for entry, value, offset in zip(rx.layout.entries, values, rx.layout.offsets,
                                        strict=True):
            try:
                if not self._apply_write(entry.ref, value):
                    chunk = bytes(data[offset:offset + entry.bits // 8])
                    self._node.data_store.setdefault(entry.ref.index, {})[
                        entry.ref.subindex] = chunk
            except SdoAbortedError as err:
                self.stats.last_error = f"RPDO{rx.number} {entry.ref} = {value}: {err}"

    # --- SDO object access ----------------------------------------------------------------

    def _on_sdo_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        self._check_refusal(index, subindex)
        if index == self.objects.error_history.index:
            if subindex == 0:
                return len(self._error_history)
            if subindex > len(self._error_history):
                raise SdoAbortedError(ABORT_NO_DATA)
            return self._error_history[subindex - 1]
        return self._dynamic_value(p.ObjectRef(index, subindex))

    def _dynamic_value(self, ref: p.ObjectRef) -> int | None:
        """The value of an object the emulator computes or holds itself, else None."""
        o = self.objects
        if ref == o.status_word:
            return self.status_word
        if ref == o.spool_actual:
            return self._actual_raw()
        if ref == o.device_type:
            return self.device_type
        if ref == o.error_register:
            return self._error_register
        if ref == o.control_word:
            return self._control_word
        if ref == o.spool_setpoint:
            return self._setpoint_raw
        if ref == o.control_deviation:
            return _clamp_int16(self._limited_setpoint_raw() - self._actual_raw())
        if ref == o.device_mode:
            return self._device_mode
        if ref == o.control_mode:
            return self._control_mode
        if ref == o.hold_setpoint:
            return self._hold_raw
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: ODVariable,
                      data: bytes | bytearray) -> None:
        self._check_refusal(index, subindex)
        value = od.decode_raw(bytes(data))
        if not isinstance(value, int):
            return
        if 0x1400 <= index < 0x1C00:
            self._check_pdo_write(index, subindex, value)
        self._apply_write(p.ObjectRef(index, subindex), value)

    def _check_refusal(self, index: int, subindex: int) -> None:
        refusal = self._sdo_refusal
        if refusal is not None:
            code, refs = refusal
            if refs is None or p.ObjectRef(index, subindex) in refs:
                raise SdoAbortedError(code)

    def _apply_write(self, ref: p.ObjectRef, value: int) -> bool:
        """Act on a written value; True if the emulator holds it itself (not the data store)."""
        o = self.objects
        if ref == o.control_word:
            self._apply_control_word(value)
        elif ref == o.spool_setpoint:
            self._setpoint_raw = value
        elif ref == o.device_mode:
            if value not in (p.DEVICE_MODE_BUS_SETPOINT, p.DEVICE_MODE_LOCAL_SETPOINT):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if self._state in (ValveState.HOLD, ValveState.ACTIVE):
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            self._device_mode = value
        elif ref == o.control_mode:
            if value not in (p.CONTROL_MODE_SPOOL_OPEN_LOOP, p.CONTROL_MODE_SPOOL_CLOSED_LOOP):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if self._state in (ValveState.HOLD, ValveState.ACTIVE):
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            self._control_mode = value
        elif ref == o.hold_setpoint:
            self._hold_raw = value
        elif ref == o.setpoint_upper_limit:
            self._upper_raw = value
            return False
        elif ref == o.setpoint_lower_limit:
            self._lower_raw = value
            return False
        elif ref == o.heartbeat_producer:
            self._heartbeat_s = value / 1000.0
            self._next_heartbeat_s = self._time(None) + self._heartbeat_s
            return False
        elif ref == o.heartbeat_consumer:
            self._set_consumer(value)
            return False
        elif ref.index == o.error_history.index and ref.subindex == 0:
            if value != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._error_history.clear()
        elif ref.index == 0x1014 and ref.subindex == 0:
            self._emcy_cob = None if value & p.PDO_COB_ID_INVALID else value & 0x7FF
            return False
        elif 0x1400 <= ref.index < 0x1C00:
            self._pdo_dirty = True
            return False
        else:
            return False
        return True

    def _set_consumer(self, value: int) -> None:
        master = (value >> 16) & 0x7F
        self._consumer_time_s = (value & 0xFFFF) / 1000.0
        self._consumer_cob = 0x700 + master if master and self._consumer_time_s > 0 else -1
        self._last_master_s = None
        self._conditions.discard(_CONDITION_MASTER)

    def _check_pdo_write(self, index: int, subindex: int, value: int) -> None:
        """CiA 301: a mapping may change only while its PDO is invalid; entries must map."""
        o = self.objects
        is_rpdo_map = o.rpdo_mapping <= index < o.rpdo_mapping + 0x200
        is_tpdo_map = o.tpdo_mapping <= index < o.tpdo_mapping + 0x200
        if not (is_rpdo_map or is_tpdo_map):
            return
        comm = (o.rpdo_communication if is_rpdo_map else o.tpdo_communication) + (
            index - (o.rpdo_mapping if is_rpdo_map else o.tpdo_mapping))
        if not self._read_int(comm, p.PDO_COB_ID_SUB) & p.PDO_COB_ID_INVALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        if subindex == 0:
            total = 0
            for sub in range(1, value + 1):
                entry = p.PdoEntry.decode(self._read_int(index, sub))
                var = self._od.get_variable(entry.ref.index, entry.ref.subindex)
                if var is None or not var.pdo_mappable or entry.bits != len(var) or (
                        is_rpdo_map and not var.writable):
                    raise SdoAbortedError(ABORT_CANNOT_MAP)
                total += entry.bits
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)

    def _read_int(self, index: int, subindex: int) -> int:
        """An integer object's value, bypassing the SDO callbacks (and any refusal)."""
        value = self._stored_value(p.ObjectRef(index, subindex))
        return value if isinstance(value, int) else 0

    def _stored_value(self, ref: p.ObjectRef) -> int | float | str | bytes | bytearray | None:
        dynamic = self._dynamic_value(ref)
        if dynamic is not None:
            return dynamic
        var = self._od.get_variable(ref.index, ref.subindex)
        if var is None:
            return None
        raw = self._node.data_store.get(ref.index, {}).get(ref.subindex)
        if raw is None:
            value: int | float | str | bytes | bytearray | None = var.default
            return value
        return var.decode_raw(raw)

    def _default(self, ref: p.ObjectRef) -> int:
        var = self._od.get_variable(ref.index, ref.subindex)
        if var is None or not isinstance(var.default, int):
            raise DriverError(f"the emulator's object dictionary lacks {ref} or its default")
        return var.default

    def _default_or(self, ref: p.ObjectRef, fallback: int) -> int:
        var = self._od.get_variable(ref.index, ref.subindex)
        return var.default if var is not None and isinstance(var.default, int) else fallback

    # --- state machine ---------------------------------------------------------------------

    def _apply_control_word(self, control_word: int) -> None:
        previous = self._control_word
        self._control_word = control_word
        state = self._state
        if state.is_fault:
            if control_word & p.BIT_R and not previous & p.BIT_R:
                self._fault_reset()
            return
        if state is ValveState.NOT_READY:
            return
        target = p.control_word_target(control_word)
        if target is None:
            self.stats.invalid_control_words += 1
            return
        self._state = target

    def _fault_reset(self) -> None:
        if self._state is ValveState.FAULT_REACTION or self._conditions:
            self.stats.refused_resets += 1
            return
        self._state = (ValveState.HOLD if self._state is ValveState.FAULT_HOLD
                       else ValveState.DISABLED)
        self._error_register = 0
        self._send_emcy(p.Emcy(p.EMCY_ERROR_RESET, 0))

    def _enter_fault(self, code: int, condition: str | None, now_s: float,
                     reaction_state: ValveState | None = None) -> None:
        if condition is not None:
            self._conditions.add(condition)
        self._error_register |= p.error_register_for(code)
        self._error_history.insert(0, code)
        del self._error_history[8:]
        self._send_emcy(p.Emcy(code, self._error_register))
        if not self._state.is_fault:
            self._state = ValveState.FAULT_REACTION
            self._fault_since_s = now_s
            self._fault_target = reaction_state or self.fault_reaction_state

    # --- values --------------------------------------------------------------------------

    def _limited_setpoint_raw(self) -> int:
        return max(self._lower_raw, min(self._upper_raw, self._setpoint_raw))

    def _status_extra_bits(self) -> int:
        if self._state is ValveState.ACTIVE and self._limited_setpoint_raw() != self._setpoint_raw:
            return p.STATUS_LIMIT_TOUCHED
        return 0

    def _actual_raw(self) -> int:
        actual = self.spool_actual_source()
        if math.isnan(actual):
            raise SimulationError("spool_actual_source returned NaN")
        return p.fraction_to_raw(actual, self._full_scale, p.INT16_MAX)

    # --- PDOs ----------------------------------------------------------------------------

    def _rebuild_pdos(self) -> None:
        """Read the PDO communication and mapping objects into fast tables."""
        self._pdo_dirty = False
        o = self.objects
        rpdos: list[_RxPdo] = []
        tpdos: list[_TxPdo] = []
        for n in range(4):
            built = self._pdo_from_od(o.rpdo_communication + n, o.rpdo_mapping + n)
            if built is not None:
                cob_id, kind, event_ms, layout = built
                rpdos.append(_RxPdo(n + 1, cob_id, layout, event_ms / 1000.0))
            built = self._pdo_from_od(o.tpdo_communication + n, o.tpdo_mapping + n)
            if built is not None:
                cob_id, kind, event_ms, layout = built
                getters = tuple(self._getter(entry.ref) for entry in layout.entries)
                tpdos.append(_TxPdo(n + 1, cob_id, layout, kind, event_ms / 1000.0, getters,
                                    next_s=self._time(None)))
        self._rpdos = rpdos
        self._tpdos = tpdos
        self._rpdo_by_cob = {rx.cob_id: rx for rx in rpdos}
        self._conditions.discard(_CONDITION_RPDO)

    def _pdo_from_od(self, comm: int, mapping: int) -> tuple[int, int, int, p.PdoLayout] | None:
        if comm not in self._od or mapping not in self._od:
            return None
        cob_id = self._read_int(comm, p.PDO_COB_ID_SUB)
        if cob_id & p.PDO_COB_ID_INVALID:
            return None
        kind = self._read_int(comm, p.PDO_TRANSMISSION_TYPE_SUB)
        event_ms = (self._read_int(comm, p.PDO_EVENT_TIMER_SUB)
                    if self._od.get_variable(comm, p.PDO_EVENT_TIMER_SUB) is not None else 0)
        entries = tuple(p.PdoEntry.decode(self._read_int(mapping, sub))
                        for sub in range(1, self._read_int(mapping, 0) + 1))
        codes = []
        for entry in entries:
            var = self._od.get_variable(entry.ref.index, entry.ref.subindex)
            code = (None if var is None or var.data_type is None
                    else p.STRUCT_CODE_BY_DATA_TYPE.get(var.data_type))
            if code is None:
                return None
            codes.append(code)
        try:
            layout = p.PdoLayout(entries, tuple(codes))
        except ValueError:
            return None
        return cob_id & 0x7FF, kind, event_ms, layout

    def _getter(self, ref: p.ObjectRef) -> Callable[[], int | float]:
        o = self.objects
        if ref == o.status_word:
            return lambda: self.status_word
        if ref == o.spool_actual:
            return self._actual_raw

        def read() -> int | float:
            value = self._stored_value(ref)
            return value if isinstance(value, (int, float)) else 0
        return read

    def _tpdo_data(self, tx: _TxPdo) -> bytes:
        return tx.layout.packer.pack(*(get() for get in tx.getters))

    def _send_tpdo(self, tx: _TxPdo, payload: bytes) -> None:
        tx.last_data = payload
        self._send(tx.cob_id, payload)

    def _event_tpdo(self, tx: _TxPdo, now_s: float) -> None:
        if tx.event_s > 0.0:
            if now_s + _EPS_S >= tx.next_s:
                self._send_tpdo(tx, self._tpdo_data(tx))
                tx.next_s = _next_due(tx.next_s, tx.event_s, now_s)
        else:
            payload = self._tpdo_data(tx)
            if payload != tx.last_data:
                self._send_tpdo(tx, payload)

    # --- sending -----------------------------------------------------------------------------

    def _send_emcy(self, emcy: p.Emcy) -> None:
        self.stats.emcy_log.append(emcy)
        if self._emcy_cob is not None and self._nmt != NMT_INITIALISING:
            self._send(self._emcy_cob, p.encode_emcy(emcy))

    def _send(self, can_id: int, data: bytes) -> None:
        self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        self.stats.frames_tx += 1

    def _malformed(self, what: str) -> None:
        self.stats.malformed_frames += 1
        self.stats.last_error = what


def _next_due(due_s: float, period_s: float, now_s: float) -> float:
    """The next deadline of a periodic duty: on the grid, never in the past (no bursts)."""
    following = due_s + period_s
    return following if following > now_s + _EPS_S else now_s + period_s


def _clamp_int16(value: int) -> int:
    return max(p.INT16_MIN, min(p.INT16_MAX, value))


def main(argv: list[str] | None = None) -> int:
    """Run the emulator in real time on a CAN channel until SIGINT / SIGTERM."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--interface", default=None, help="python-can interface (socketcan)")
    parser.add_argument("--channel", default=None, help="CAN channel (vcan0)")
    parser.add_argument("--bitrate", type=int, default=None)
    parser.add_argument("--node-id", type=int, default=32)
    parser.add_argument("--eds", default=str(DEFAULT_EDS_PATH))
    args = parser.parse_args(argv)
    kwargs: dict[str, Any] = {k: v for k, v in (("interface", args.interface),
                                                ("channel", args.channel),
                                                ("bitrate", args.bitrate)) if v is not None}
    bus = can.Bus(**kwargs)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    with Cia408ValveEmulator(bus, args.node_id, eds=args.eds, own_bus=True) as emulator:
        emulator.start_thread()
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
