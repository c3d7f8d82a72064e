"""Capturing the CAN bus of the valve link to a file Vector tools and can-utils read.

The valve driver owns its bus and reads it from the loop thread without a Notifier;
the capture never touches that bus. It opens a SECOND python-can bus on the same
interface and channel: SocketCAN and python-can's ``virtual`` interface both deliver
every frame on the channel to every other bus instance, so the capture sees the
driver's setpoint RPDO and SYNC as well as the valve's TPDO, heartbeat and EMCY.
A :class:`can.Notifier` (its own thread, off the loop thread) hands each frame to a
python-can writer chosen by the file's suffix (:func:`can.Logger`): ``.blf`` and
``.asc`` for Vector tools, ``.log`` in ``candump -L`` format for can-utils.

A capture that cannot be opened (no such interface, a folder that is missing) is
logged and leaves control alone: :meth:`CanCapture.start` returns False and never
raises. A write that fails (disk full) is counted, logged once, and the frames are
dropped, never queued without bound. :meth:`CanCapture.stop` stops the thread, then
writes the frames still queued on the capture bus (so in a lock-step run on the
``virtual`` bus the file holds every frame sent before the stop), closes the file
and logs the counts (``can_capture_stopped``).

``{run}`` in the file name is replaced by the run id, so that a restart does not
overwrite the capture of the run that just ended (``/var/log/asmcd/can-{run}.blf``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import can
import structlog

from asmcd.errors import ConfigError

log = structlog.get_logger("asmcd.capture")

CAPTURE_SUFFIXES = (".blf", ".asc", ".log")
"""Formats of a capture file, by suffix: Vector BLF, Vector ASC, candump -L."""

_NOTIFIER_TIMEOUT_S = 0.05
_DRAIN_LIMIT = 1_000_000

BusFactory = Callable[..., can.BusABC]


def check_capture_path(path: str | Path, key: str = "capture.can_file") -> Path:
    """``path`` if its suffix names a capture format; ConfigError naming ``key`` if not."""
    path = Path(path)
    if path.suffix.lower() not in CAPTURE_SUFFIXES:
        raise ConfigError(key, f"{str(path)!r}: the suffix picks the format; use one of "
                               f"{', '.join(CAPTURE_SUFFIXES)}")
    return path


class _Recorder(can.Listener):
    """Counts frames and writes them; a failing writer is counted, never raised."""

    def __init__(self, writer: can.Listener, on_first_error: Callable[[str], None]) -> None:
        self.writer = writer
        self.frames = 0
        self.error_frames = 0
        self.written = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self._on_first_error = on_first_error
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames += 1
            if msg.is_error_frame:
                self.error_frames += 1
            try:
                self.writer.on_message_received(msg)
            except (OSError, ValueError, can.CanError) as err:
                self.write_errors += 1
                first = self.last_error is None
                self.last_error = repr(err)
                if first:
                    self._on_first_error(self.last_error)
            else:
                self.written += 1

    def on_error(self, exc: Exception) -> None:
        with self._lock:
            self.last_error = repr(exc)

    def stop(self) -> None:
        """Called by the Notifier; the file is closed by :meth:`CanCapture.stop` instead."""


class CanCapture:
    """One capture file fed from a second bus on the valve's channel (module docstring)."""

    def __init__(self, path: str | Path, *, interface: str | None, channel: str | None,
                 bitrate: int | None = None, run_id: str = "",
                 bus_factory: BusFactory = can.Bus) -> None:
        self.path = check_capture_path(str(path).replace("{run}", run_id), "capture.can_file")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self._bus_factory = bus_factory
        self._bus: can.BusABC | None = None
        self._writer: can.Listener | None = None
        self._notifier: can.Notifier | None = None
        self._recorder: _Recorder | None = None
        self.failure: str | None = None
        self.running = False

    @classmethod
    def from_config(cls, config: Any, run_id: str = "") -> CanCapture | None:
        """The capture ``[capture] can_file`` asks for on the ``[valve]`` bus, or None."""
        path = config.capture.can_file
        if path is None:
            return None
        options: Mapping[str, Any] = config.valve.options
        bitrate = options.get("bitrate")
        return cls(path, interface=options.get("interface"), channel=options.get("channel"),
                   bitrate=bitrate if isinstance(bitrate, int) else None, run_id=run_id)

    def start(self) -> bool:
        """Open the bus and the file, start the thread; False (logged) if that failed."""
        kwargs = {k: v for k, v in (("interface", self.interface), ("channel", self.channel),
                                    ("bitrate", self.bitrate)) if v is not None}
        try:
            self._bus = self._bus_factory(receive_own_messages=False, **kwargs)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(self.path))
            self._recorder = _Recorder(self._writer, self._write_failed)
            self._notifier = can.Notifier(self._bus, [self._recorder],
                                          timeout=_NOTIFIER_TIMEOUT_S)
        except (OSError, ValueError, ImportError, can.CanError) as err:
            self.failure = f"{type(err).__name__}: {err}"
            log.warning("can_capture_failed", path=str(self.path), reason=self.failure,
                        note="control runs on without the capture", **kwargs)
            self._close_quietly()
            return False
        self.running = True
        log.info("can_capture_started", path=str(self.path), format=self.path.suffix.lower(),
                 **kwargs)
        return True

    def _write_failed(self, error: str) -> None:
        log.warning("can_capture_write_failed", path=str(self.path), error=error,
                    note="frames are dropped until writes succeed again")

    def stop(self) -> dict[str, Any]:
        """Stop the thread, write what is still queued, close the file; the counts (logged)."""
        if not self.running:
            return self.stats()
        self.running = False
        notifier, bus, recorder = self._notifier, self._bus, self._recorder
        assert notifier is not None and bus is not None and recorder is not None
        notifier.stop(timeout=1.0)
        drained = 0
        try:
            while drained < _DRAIN_LIMIT and (msg := bus.recv(0.0)) is not None:
                recorder.on_message_received(msg)
                drained += 1
        except can.CanError as err:
            recorder.on_error(err)
        self._close_quietly()
        stats = self.stats()
        log.info("can_capture_stopped", **stats)
        return stats

    def _close_quietly(self) -> None:
        writer, bus = self._writer, self._bus
        self._writer = self._bus = None
        if writer is not None:
            try:
                writer.stop()
            except (OSError, ValueError) as err:
                if self._recorder is not None:
                    self._recorder.write_errors += 1
                    self._recorder.last_error = repr(err)
        if bus is not None:
            bus.shutdown()

    def stats(self) -> dict[str, Any]:
        r = self._recorder
        out: dict[str, Any] = {"path": str(self.path), "running": self.running,
                               "failure": self.failure}
        if r is not None:
            out.update(frames=r.frames, written=r.written, error_frames=r.error_frames,
                       write_errors=r.write_errors, last_error=r.last_error)
        try:
            out["bytes"] = self.path.stat().st_size
        except OSError:
            out["bytes"] = None
        return out
