"""The CiA 408 valve protocol as both sides see it: COB-IDs, objects, words, scaling, EMCY.

One description shared by the host driver (:mod:`drivers.cia408`) and the device
emulator (:mod:`drivers.emulators.cia408_valve`), so that the two can only disagree
where a test would notice. Everything here is plain data and pure functions, no I/O.
Every number is a default taken from CiA 301 (communication) and CiA 408 (the fluid
power profile, as documented in the public Moog ACV CANopen manual, see
``/work/shared/reference/protocols.md`` section 2); each one can be overridden through
:class:`CobIds` and :class:`Cia408Objects` because a real valve's EDS file may differ.

Status and control words (CiA 408, objects 0x6040 / 0x6041): bits 0-3 are D (disable),
H (hold enable), M (device mode active enable) and R (control word: reset fault on a
rising edge; status word: ready). The device state is read from the status-word bits
R M H D, see :data:`STATE_BY_RMHD`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, replace
from pathlib import Path

from drivers.base import ValveState
from drivers.errors import ProtocolError

#: The emulator's object dictionary (EDS), also the host driver's default for the valve.
DEFAULT_EDS_PATH = Path(__file__).parent / "emulators" / "cia408_valve.eds"

# --- CiA 301 NMT ---------------------------------------------------------------------------

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

#: Heartbeat / NMT state bytes (the heartbeat payload).
NMT_STATE_BOOTUP = 0x00
NMT_STATE_STOPPED = 0x04
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_PRE_OPERATIONAL = 0x7F

NMT_STATE_NAMES: dict[int, str] = {
    NMT_STATE_BOOTUP: "boot-up",
    NMT_STATE_STOPPED: "stopped",
    NMT_STATE_OPERATIONAL: "operational",
    NMT_STATE_PRE_OPERATIONAL: "pre-operational",
}


def nmt_payload(command: int, node_id: int) -> bytes:
    """The two data bytes of an NMT command frame (COB-ID 0x000): command, node id."""
    return bytes((command & 0xFF, node_id & 0x7F))


def heartbeat_payload(nmt_state: int) -> bytes:
    """The one data byte of a heartbeat frame (COB-ID 0x700 + node id)."""
    return bytes((nmt_state & 0x7F,))


# --- COB-IDs ---------------------------------------------------------------------------------

def default_tpdo_cob_id(node_id: int, number: int) -> int:
    """CiA 301 predefined connection set: TPDO1..4 at 0x180 / 0x280 / 0x380 / 0x480 + node."""
    if not 1 <= number <= 4:
        raise ValueError(f"TPDO{number} has no predefined COB-ID; configure one")
    return 0x80 + 0x100 * number + node_id


def default_rpdo_cob_id(node_id: int, number: int) -> int:
    """CiA 301 predefined connection set: RPDO1..4 at 0x200 / 0x300 / 0x400 / 0x500 + node."""
    if not 1 <= number <= 4:
        raise ValueError(f"RPDO{number} has no predefined COB-ID; configure one")
    return 0x100 + 0x100 * number + node_id


@dataclass(frozen=True, slots=True)
class CobIds:
    """The 11-bit identifiers of every service the valve link uses."""

    nmt: int
    sync: int
    emcy: int
    rpdo: int
    tpdo: int
    sdo_rx: int
    sdo_tx: int
    heartbeat: int
    master_heartbeat: int

    @classmethod
    def for_node(cls, node_id: int, master_node_id: int = 1, rpdo_number: int = 1,
                 tpdo_number: int = 1, **overrides: int) -> CobIds:
        """The CiA 301 predefined connection set for ``node_id``, with ``overrides`` applied.

        ``rpdo`` / ``tpdo`` are the setpoint and status PDOs (``rpdo_number`` /
        ``tpdo_number``); ``sdo_rx`` is the server's request channel (0x600 + node),
        ``sdo_tx`` its response channel (0x580 + node).
        """
        ids = cls(
            nmt=0x000,
            sync=0x080,
            emcy=0x080 + node_id,
            rpdo=(default_rpdo_cob_id(node_id, rpdo_number) if "rpdo" not in overrides
                  else overrides["rpdo"]),
            tpdo=(default_tpdo_cob_id(node_id, tpdo_number) if "tpdo" not in overrides
                  else overrides["tpdo"]),
            sdo_rx=0x600 + node_id,
            sdo_tx=0x580 + node_id,
            heartbeat=0x700 + node_id,
            master_heartbeat=0x700 + master_node_id,
        )
        return replace(ids, **overrides) if overrides else ids


# --- Object dictionary -----------------------------------------------------------------------

@dataclass(frozen=True, slots=True, order=True)
class ObjectRef:
    """An object dictionary entry: 16-bit index and 8-bit sub-index."""

    index: int
    subindex: int = 0

    def __post_init__(self) -> None:
        if not (0 <= self.index <= 0xFFFF and 0 <= self.subindex <= 0xFF):
            raise ValueError(f"object 0x{self.index:X}.{self.subindex:X} out of range")

    def __str__(self) -> str:
        return f"0x{self.index:04X}.{self.subindex:02X}"

    @classmethod
    def parse(cls, text: str) -> ObjectRef:
        """Parse ``"0x6300.01"``, ``"6300sub1"`` or ``"0x6040"`` (sub-index 0); hex throughout."""
        cleaned = text.strip().lower().replace("sub", ".")
        index_text, _, sub_text = cleaned.partition(".")
        try:
            index = int(index_text.removeprefix("0x"), 16)
            subindex = int(sub_text.removeprefix("0x"), 16) if sub_text else 0
            return cls(index, subindex)
        except ValueError as err:
            raise ValueError(f"{text!r} is not an object reference like '0x6300.01'") from err


@dataclass(frozen=True, slots=True)
class Cia408Objects:
    """Where the CiA 301 / CiA 408 objects the valve link uses live in the dictionary."""

    device_type: ObjectRef = ObjectRef(0x1000)
    error_register: ObjectRef = ObjectRef(0x1001)
    #: Pre-defined error field: sub 0 the number of errors, sub 1 the newest (code in bits 0-15).
    error_history: ObjectRef = ObjectRef(0x1003, 1)
    heartbeat_consumer: ObjectRef = ObjectRef(0x1016, 1)
    heartbeat_producer: ObjectRef = ObjectRef(0x1017)
    control_word: ObjectRef = ObjectRef(0x6040)
    status_word: ObjectRef = ObjectRef(0x6041)
    device_mode: ObjectRef = ObjectRef(0x6042)
    control_mode: ObjectRef = ObjectRef(0x6043)
    spool_setpoint: ObjectRef = ObjectRef(0x6300, 1)
    spool_actual: ObjectRef = ObjectRef(0x6301, 1)
    reference_value: ObjectRef = ObjectRef(0x6311, 1)
    hold_setpoint: ObjectRef = ObjectRef(0x6314, 1)
    setpoint_upper_limit: ObjectRef = ObjectRef(0x6320, 1)
    setpoint_lower_limit: ObjectRef = ObjectRef(0x6321, 1)
    control_deviation: ObjectRef = ObjectRef(0x6350, 1)
    rpdo_communication: int = 0x1400
    rpdo_mapping: int = 0x1600
    tpdo_communication: int = 0x1800
    tpdo_mapping: int = 0x1A00


#: The CiA 301 / CiA 408 default object locations.
DEFAULT_OBJECTS = Cia408Objects()

#: Sub-indices of a PDO communication record (CiA 301 0x1400+n / 0x1800+n).
PDO_COB_ID_SUB = 1
PDO_TRANSMISSION_TYPE_SUB = 2
PDO_INHIBIT_TIME_SUB = 3
PDO_EVENT_TIMER_SUB = 5
#: Bit 31 of a PDO COB-ID entry: the PDO does not exist / is not valid.
PDO_COB_ID_INVALID = 1 << 31
#: Transmission types: 1..240 = synchronous every n-th SYNC; 254/255 = event driven.
TRANSMISSION_SYNC_EVERY = 1
TRANSMISSION_EVENT_PROFILE = 255

#: CiA 408 device mode 0x6042 and control mode 0x6043 values.
DEVICE_MODE_BUS_SETPOINT = 1
DEVICE_MODE_LOCAL_SETPOINT = 2
CONTROL_MODE_SPOOL_OPEN_LOOP = 1
CONTROL_MODE_SPOOL_CLOSED_LOOP = 2

#: Expected low 16 bits of 0x1000 for a CiA 408 device.
DEVICE_PROFILE_CIA408 = 408


# --- Control and status words ---------------------------------------------------------------

BIT_D = 0x0001
BIT_H = 0x0002
BIT_M = 0x0004
BIT_R = 0x0008
#: Status-word bits beyond the state (CiA 408): ramp running, limit touched, control deviation.
STATUS_RAMP_RUNNING = 1 << 9
STATUS_LIMIT_TOUCHED = 1 << 10
STATUS_CONTROL_DEVIATION = 1 << 11

CONTROL_WORD_INIT = 0x0000
CONTROL_WORD_DISABLED = BIT_D
CONTROL_WORD_HOLD = BIT_D | BIT_H
CONTROL_WORD_ACTIVE = BIT_D | BIT_H | BIT_M
CONTROL_WORD_RESET_FAULT = BIT_R

#: Device state by status-word bits R M H D (bit 3..0), CiA 408.
STATE_BY_RMHD: dict[int, ValveState] = {
    0b0000: ValveState.NOT_READY,
    0b1000: ValveState.INIT,
    0b1001: ValveState.DISABLED,
    0b1011: ValveState.HOLD,
    0b1111: ValveState.ACTIVE,
    0b0001: ValveState.FAULT_DISABLED,
    0b0011: ValveState.FAULT_HOLD,
    0b0111: ValveState.FAULT_REACTION,
}
RMHD_BY_STATE: dict[ValveState, int] = {state: bits for bits, state in STATE_BY_RMHD.items()}

#: The state a control word asks for, by its bits M H D (a reset edge is handled apart).
STATE_BY_CONTROL_MHD: dict[int, ValveState] = {
    CONTROL_WORD_INIT: ValveState.INIT,
    CONTROL_WORD_DISABLED: ValveState.DISABLED,
    CONTROL_WORD_HOLD: ValveState.HOLD,
    CONTROL_WORD_ACTIVE: ValveState.ACTIVE,
}
CONTROL_WORD_BY_STATE: dict[ValveState, int] = {
    state: word for word, state in STATE_BY_CONTROL_MHD.items()}


def state_from_status_word(status_word: int) -> ValveState:
    """The device state encoded in status-word bits 0-3 (other bits ignored); UNKNOWN if none."""
    return STATE_BY_RMHD.get(status_word & 0x000F, ValveState.UNKNOWN)


def status_word_for(state: ValveState, extra_bits: int = 0) -> int:
    """The status word a device in ``state`` reports (``extra_bits``: bits 4-15)."""
    try:
        return RMHD_BY_STATE[state] | (extra_bits & 0xFFF0)
    except KeyError:
        raise ValueError(f"{state} has no status-word encoding") from None


def control_word_target(control_word: int) -> ValveState | None:
    """The state control-word bits M H D ask for, or None for an invalid combination."""
    return STATE_BY_CONTROL_MHD.get(control_word & 0x0007)


# --- INTEGER16 scaling ----------------------------------------------------------------------

#: 0x6311 reference value: the raw value of +100 % spool stroke.
FULL_SCALE = 16384
INT16_MIN = -32768
INT16_MAX = 32767


def fraction_to_raw(fraction: float, full_scale: int = FULL_SCALE,
                    limit: int = FULL_SCALE) -> int:
    """Normalised spool value (+1 = +100 %) to INTEGER16, rounded, clamped to +-``limit``.

    Rounds half away from zero so that the mapping is odd-symmetric (no bias between
    opening directions). Raises ValueError for NaN; infinities clamp.
    """
    if math.isnan(fraction):
        raise ValueError("spool value is NaN")
    scaled = fraction * full_scale
    if scaled >= limit:
        return limit
    if scaled <= -limit:
        return -limit
    return int(scaled + 0.5) if scaled >= 0.0 else -int(0.5 - scaled)


def raw_to_fraction(raw: int, full_scale: int = FULL_SCALE) -> float:
    """INTEGER16 spool value to normalised (+1 = +100 %)."""
    return raw / full_scale


# --- PDO mapping -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class PdoEntry:
    """One mapped object of a PDO (CiA 301 mapping entry: index << 16 | sub << 8 | bits)."""

    ref: ObjectRef
    bits: int

    def encode(self) -> int:
        """The UNSIGNED32 mapping-parameter value."""
        return (self.ref.index << 16) | (self.ref.subindex << 8) | (self.bits & 0xFF)

    @classmethod
    def decode(cls, value: int) -> PdoEntry:
        return cls(ObjectRef((value >> 16) & 0xFFFF, (value >> 8) & 0xFF), value & 0xFF)


def default_rpdo_mapping(objects: Cia408Objects = DEFAULT_OBJECTS) -> tuple[PdoEntry, ...]:
    """The setpoint PDO: control word 0x6040 and spool setpoint 0x6300.01 (4 bytes)."""
    return (PdoEntry(objects.control_word, 16), PdoEntry(objects.spool_setpoint, 16))


def default_tpdo_mapping(objects: Cia408Objects = DEFAULT_OBJECTS) -> tuple[PdoEntry, ...]:
    """The status PDO: status word 0x6041 and spool actual value 0x6301.01 (4 bytes)."""
    return (PdoEntry(objects.status_word, 16), PdoEntry(objects.spool_actual, 16))


@dataclass(frozen=True)
class PdoLayout:
    """Byte layout of a PDO: where each mapped object sits and how it is packed.

    Only byte-aligned mappings are supported (every entry a whole number of bytes), which
    covers every CiA 408 valve object; ``codes`` are struct codes without byte order.
    """

    entries: tuple[PdoEntry, ...]
    codes: tuple[str, ...]
    packer: struct.Struct = field(init=False, repr=False, compare=False)
    offsets: tuple[int, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.entries) != len(self.codes):
            raise ValueError("one struct code per mapped entry")
        offsets: list[int] = []
        position = 0
        for entry, code in zip(self.entries, self.codes, strict=True):
            size = struct.calcsize("<" + code)
            if entry.bits != 8 * size:
                raise ValueError(f"{entry.ref}: {entry.bits} bits mapped, type has {8 * size}")
            offsets.append(position)
            position += size
        if position > 8:
            raise ValueError(f"PDO of {position} bytes exceeds the 8 bytes of a CAN frame")
        object.__setattr__(self, "packer", struct.Struct("<" + "".join(self.codes)))
        object.__setattr__(self, "offsets", tuple(offsets))

    @property
    def size(self) -> int:
        return self.packer.size

    def position(self, ref: ObjectRef) -> int | None:
        """Index of ``ref`` among the entries, None if it is not mapped."""
        for i, entry in enumerate(self.entries):
            if entry.ref == ref:
                return i
        return None

    def field_struct(self, i: int) -> tuple[struct.Struct, int]:
        """A struct for entry ``i`` alone and its byte offset (for pack_into / unpack_from)."""
        return struct.Struct("<" + self.codes[i]), self.offsets[i]


# --- EMCY ------------------------------------------------------------------------------------

EMCY_STRUCT = struct.Struct("<HB5s")

EMCY_ERROR_RESET = 0x0000
EMCY_GENERIC = 0x1000
EMCY_DEVICE_HARDWARE = 0x5000
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_RPDO_TIMEOUT = 0x8250

#: CiA 301 error register 0x1001 bits.
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_CURRENT = 0x02
ERROR_REGISTER_VOLTAGE = 0x04
ERROR_REGISTER_TEMPERATURE = 0x08
ERROR_REGISTER_COMMUNICATION = 0x10

#: CiA 301 emergency error codes by (code, mask), most specific first.
_EMCY_DESCRIPTIONS: tuple[tuple[int, int, str], ...] = (
    (0x8110, 0xFFFF, "CAN overrun"),
    (0x8120, 0xFFFF, "CAN error passive"),
    (0x8130, 0xFFFF, "life guard or heartbeat error"),
    (0x8140, 0xFFFF, "recovered from bus off"),
    (0x8210, 0xFFFF, "PDO not processed due to length error"),
    (0x8220, 0xFFFF, "PDO length exceeded"),
    (0x8250, 0xFFFF, "RPDO timeout"),
    (0x0000, 0xFF00, "error reset / no error"),
    (0x1000, 0xFF00, "generic error"),
    (0x2000, 0xF000, "current"),
    (0x3000, 0xF000, "voltage"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8100, 0xFF00, "communication"),
    (0x8200, 0xFF00, "protocol error"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def describe_emcy_code(code: int) -> str:
    """A short CiA 301 description of an emergency error code."""
    for value, mask, text in _EMCY_DESCRIPTIONS:
        if code & mask == value:
            return text
    return "unknown"


def error_register_for(code: int) -> int:
    """The error register 0x1001 a device sets with EMCY ``code`` (0 for an error reset)."""
    if code & 0xFF00 == 0:
        return 0
    register = ERROR_REGISTER_GENERIC
    family = code & 0xF000
    if family == 0x2000:
        register |= ERROR_REGISTER_CURRENT
    elif family == 0x3000:
        register |= ERROR_REGISTER_VOLTAGE
    elif family == 0x4000:
        register |= ERROR_REGISTER_TEMPERATURE
    elif code & 0xFF00 in (0x8100, 0x8200):
        register |= ERROR_REGISTER_COMMUNICATION
    return register


@dataclass(frozen=True, slots=True)
class Emcy:
    """One emergency message: error code, error register 0x1001, 5 manufacturer bytes."""

    code: int
    register: int
    vendor: bytes = bytes(5)

    @property
    def is_error_reset(self) -> bool:
        """Codes 0x00xx announce that the device's errors have cleared."""
        return self.code & 0xFF00 == 0

    def __str__(self) -> str:
        text = (f"EMCY 0x{self.code:04X} ({describe_emcy_code(self.code)}), "
                f"error register 0x{self.register:02X}")
        return text + f", vendor {self.vendor.hex(' ')}" if any(self.vendor) else text


def encode_emcy(emcy: Emcy) -> bytes:
    """The 8 data bytes of an EMCY frame: code (u16 LE), register (u8), 5 vendor bytes."""
    return EMCY_STRUCT.pack(emcy.code & 0xFFFF, emcy.register & 0xFF, emcy.vendor[:5])


def decode_emcy(data: bytes | bytearray) -> Emcy:
    """Decode an EMCY payload; raises ProtocolError unless it is exactly 8 bytes."""
    if len(data) != EMCY_STRUCT.size:
        raise ProtocolError(f"EMCY payload of {len(data)} bytes, expected 8: {bytes(data).hex()}")
    code, register, vendor = EMCY_STRUCT.unpack(bytes(data))
    return Emcy(code, register, vendor)


# --- SocketCAN error frames ------------------------------------------------------------------

#: linux/can/error.h error classes (in the error frame's CAN id) and controller bits (data[1]).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20


def describe_error_frame(can_id: int, data: bytes | bytearray) -> tuple[str, bool]:
    """What a SocketCAN error frame reports, and whether the link is lost (bus off, passive).

    Single bit, stuff or ACK errors are retried by the CAN controller itself, so they are
    counted but do not fault the valve; bus-off and error-passive do.
    """
    if can_id & CAN_ERR_BUSOFF:
        return "CAN bus off", True
    if can_id & CAN_ERR_CRTL and len(data) > 1 and data[1] & (
            CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        return "CAN controller error passive", True
    names = [name for bit, name in ((CAN_ERR_TX_TIMEOUT, "tx timeout"),
                                    (CAN_ERR_LOSTARB, "lost arbitration"),
                                    (CAN_ERR_CRTL, "controller problem"),
                                    (CAN_ERR_PROT, "protocol violation"),
                                    (CAN_ERR_TRX, "transceiver"),
                                    (CAN_ERR_ACK, "no ACK"),
                                    (CAN_ERR_BUSERROR, "bus error"),
                                    (CAN_ERR_RESTARTED, "controller restarted"))
             if can_id & bit]
    return "CAN error frame: " + (", ".join(names) if names else f"class 0x{can_id:X}"), False


#: struct codes of the CiA 301 basic data types, by EDS DataType number.
STRUCT_CODE_BY_DATA_TYPE: dict[int, str] = {
    0x01: "?",  # BOOLEAN
    0x02: "b",  # INTEGER8
    0x03: "h",  # INTEGER16
    0x04: "i",  # INTEGER32
    0x05: "B",  # UNSIGNED8
    0x06: "H",  # UNSIGNED16
    0x07: "I",  # UNSIGNED32
    0x08: "f",  # REAL32
    0x11: "d",  # REAL64
    0x15: "q",  # INTEGER64
    0x1B: "Q",  # UNSIGNED64
}
