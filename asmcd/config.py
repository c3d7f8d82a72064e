"""The daemon's configuration: TOML in, typed and validated settings out.

``asmcd run --config /etc/asmcd/asmcd.toml`` and ``asmcd check-config FILE`` read
this. Every value is checked when the file is read, and every error is a
:class:`~asmcd.errors.ConfigError` whose key is the dotted path
(``axis.max_position_m: must be above axis.min_position_m``). The ``[encoder]``
and ``[valve]`` tables name a driver; the rest of each table is validated by that
driver's ``from_config``, which names its keys the same way. The annotated example
``systemd/asmcd.toml`` documents every key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asmcd.axis import AxisLimits
from asmcd.errors import ConfigError
from asmcd.realtime import RealtimeSettings
from asmcd.tables import Table, load_toml

LOG_FORMATS = ("auto", "json", "console")
LOG_LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True, slots=True)
class LoopSettings:
    period_s: float
    overrun_fault_streak: int
    status_interval_s: float
    realtime: RealtimeSettings
    encoder_lead_s: float | None = None
    """Request the encoder this long before each deadline (0: off; None: automatic)."""


@dataclass(frozen=True, slots=True)
class DriverSettings:
    """A driver name and its own table, validated by the driver's ``from_config``."""

    driver: str
    options: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class ControllerSettings:
    kind: str
    preset: str | None
    overrides: Mapping[str, Any]
    state_file: Path | None


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    resolution_m: float
    options: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class TelemetrySettings:
    directory: Path | None
    max_file_bytes: int
    max_files: int


@dataclass(frozen=True, slots=True)
class LoggingSettings:
    level: str
    format: str


@dataclass(frozen=True, slots=True)
class SocketSettings:
    path: Path | None
    group: str | None
    mode: int


@dataclass(frozen=True, slots=True)
class CaptureSettings:
    """``[capture]``: ``can_file`` records the valve's CAN bus (suffix: .blf, .asc, .log)."""

    can_file: Path | None = None


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    loop: LoopSettings
    encoder: DriverSettings
    valve: DriverSettings
    controller: ControllerSettings
    estimator: EstimatorSettings
    axis: AxisLimits
    telemetry: TelemetrySettings
    logging: LoggingSettings
    socket: SocketSettings
    source: str = field(default="<mapping>")
    capture: CaptureSettings = field(default_factory=CaptureSettings)

    def summary(self) -> dict[str, Any]:
        """What the start-up log line shows: the settings a rig engineer checks first."""
        from asmcd.control import resolve_preset

        return {
            "source": self.source,
            "period_s": self.loop.period_s,
            "encoder": self.encoder.driver,
            "encoder_port": self.encoder.options.get("port"),
            "valve": self.valve.driver,
            "valve_channel": self.valve.options.get("channel"),
            "valve_node_id": self.valve.options.get("node_id"),
            "controller": self.controller.kind,
            "preset": resolve_preset(self.controller.kind, self.loop.period_s,
                                     self.controller.preset).name,
            "limits_m": [self.axis.min_position_m, self.axis.max_position_m],
        }


def _loop(table: Table) -> LoopSettings:
    rt = table.table("realtime")
    realtime = RealtimeSettings(
        fifo_priority=rt.integer("fifo_priority", 0, min=0, max=99),
        cpus=tuple(rt.integers("cpus", [])),
        lock_memory=rt.flag("lock_memory", False),
        freeze_gc=rt.flag("freeze_gc", False),
    )
    rt.finish()
    settings = LoopSettings(
        period_s=table.number("period_s", min=1e-4, max=1.0),
        overrun_fault_streak=table.integer("overrun_fault_streak", 10, min=1),
        status_interval_s=table.positive("status_interval_s", 5.0),
        realtime=realtime,
        encoder_lead_s=(table.number("encoder_lead_s", min=0.0)
                        if "encoder_lead_s" in table else None),
    )
    if settings.encoder_lead_s is not None and settings.encoder_lead_s >= settings.period_s:
        raise ConfigError("loop.encoder_lead_s", f"must be shorter than loop.period_s "
                                                 f"({settings.period_s:g} s)")
    table.finish()
    return settings


def _driver(table: Table) -> DriverSettings:
    driver = table.text("driver")
    return DriverSettings(driver=driver, options=table.rest())


def _controller(table: Table) -> ControllerSettings:
    kind = table.text("kind", "asmc", choices=("asmc", "pid"))
    preset = table.optional_text("preset")
    state = table.optional_text("state_file")
    return ControllerSettings(kind=kind, preset=preset, overrides=table.rest(),
                              state_file=Path(state) if state else None)


def _estimator(table: Table) -> EstimatorSettings:
    resolution_m = table.positive("resolution_m", 5e-6)
    return EstimatorSettings(resolution_m=resolution_m, options=table.rest())


def _axis(table: Table, period_s: float) -> AxisLimits:
    limits = AxisLimits(
        min_position_m=table.number("min_position_m"),
        max_position_m=table.number("max_position_m"),
        max_speed_m_per_s=table.positive("max_speed_m_per_s"),
        following_error_m=table.positive("following_error_m"),
        min_following_error_m=table.positive("min_following_error_m"),
        encoder_stale_s=table.positive("encoder_stale_s", max(3.0 * period_s, 0.02)),
        encoder_max_bad_cycles=table.integer("encoder_max_bad_cycles", 3, min=1),
        stop_deceleration_m_per_s2=table.positive("stop_deceleration_m_per_s2", 0.05),
        valve_activation_s=table.positive("valve_activation_s", max(5.0 * period_s, 0.2)),
        overrun_faults=table.flag("overrun_faults", True),
    )
    table.finish()
    return limits


def _telemetry(table: Table) -> TelemetrySettings:
    directory = table.optional_text("directory")
    settings = TelemetrySettings(
        directory=Path(directory) if directory else None,
        max_file_bytes=table.integer("max_file_bytes", 256 * 1024 * 1024, min=64 * 1024),
        max_files=table.integer("max_files", 8, min=1),
    )
    table.finish()
    return settings


def _logging(table: Table) -> LoggingSettings:
    settings = LoggingSettings(level=table.text("level", "info", choices=LOG_LEVELS),
                               format=table.text("format", "auto", choices=LOG_FORMATS))
    table.finish()
    return settings


def _socket(table: Table) -> SocketSettings:
    path = table.optional_text("path")
    group = table.optional_text("group")
    mode = table.integer("mode", 0o660, min=0, max=0o777)
    table.finish()
    return SocketSettings(path=Path(path) if path else None, group=group, mode=mode)


def _capture(table: Table) -> CaptureSettings:
    from asmcd.capture import check_capture_path

    can_file = table.optional_text("can_file")
    settings = CaptureSettings(
        can_file=check_capture_path(can_file, table.key("can_file")) if can_file else None)
    table.finish()
    return settings


def config_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> DaemonConfig:
    """Validate a parsed TOML document; drivers' own keys are checked by :func:`check`."""
    root = Table(data)
    loop = _loop(root.table("loop", required=True))
    config = DaemonConfig(
        loop=loop,
        encoder=_driver(root.table("encoder", required=True)),
        valve=_driver(root.table("valve", required=True)),
        controller=_controller(root.table("controller")),
        estimator=_estimator(root.table("estimator")),
        axis=_axis(root.table("axis", required=True), loop.period_s),
        telemetry=_telemetry(root.table("telemetry")),
        logging=_logging(root.table("logging")),
        socket=_socket(root.table("socket")),
        source=source,
        capture=_capture(root.table("capture")),
    )
    root.finish()
    return config


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate ``path`` (the daemon's TOML file)."""
    return config_from_mapping(load_toml(path), source=str(path))


def check(config: DaemonConfig) -> list[str]:
    """Validate what only the drivers and the controller know; return notes for the user.

    Each driver is built from its table and closed again, so every key is checked by
    the code that uses it; a device that cannot be opened on this machine (no serial
    port, no CAN interface) is a note, not an error, so a file can be checked away from
    the rig. The encoder link is checked against the loop period. Raises ConfigError
    naming the key on the first invalid value.
    """
    from asmcd.control import make_controller, resolve_preset
    from asmcd.estimate import VelocityEstimator
    from drivers.base import encoder_class, valve_class
    from drivers.errors import DriverError

    notes: list[str] = []
    period_s = config.loop.period_s
    try:
        encoder = encoder_class(config.encoder.driver).from_config(config.encoder.options,
                                                                  period_s=period_s)
    except ConfigError as err:
        if err.key == "controller.period_s":
            raise ConfigError("loop.period_s", err.reason) from err
        raise
    except DriverError as err:
        notes.append(f"encoder: settings valid, but the device cannot be opened here: {err}")
    else:
        notes.append(f"encoder link: {encoder.min_period_s() * 1e3:.2f} ms per sample "
                     f"(loop period {period_s * 1e3:g} ms)")
        encoder.close()
    try:
        valve_class(config.valve.driver).from_config(config.valve.options).close()
    except ConfigError:
        raise  # a DriverConfigError is also a DriverError: bad settings are not a note
    except DriverError as err:
        notes.append(f"valve: settings valid, but the device cannot be opened here: {err}")
    make_controller(config.controller.kind, period_s, config.controller.preset,
                    config.controller.overrides)
    VelocityEstimator(period_s, config.estimator.resolution_m, **dict(config.estimator.options))
    preset = resolve_preset(config.controller.kind, period_s, config.controller.preset)
    notes.append(f"controller: {config.controller.kind}, preset {preset.name}")
    return notes
