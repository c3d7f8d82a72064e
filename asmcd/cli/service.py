"""``asmcd run``, ``check-config``, ``demo`` and ``rig``: the daemon and its stand-ins."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Any

import structlog

from asmcd.cli.common import dumps, finite_float, positive_float
from asmcd.errors import ConfigError


def add_service_parsers(subparsers: Any) -> None:
    run = subparsers.add_parser(
        "run", help="run the controller daemon (the systemd service's entry point)")
    run.add_argument("--config", type=Path, default=Path("/etc/asmcd/asmcd.toml"),
                     help="configuration file (default /etc/asmcd/asmcd.toml)")
    run.set_defaults(handler=_run)

    check = subparsers.add_parser("check-config", help="validate a configuration file")
    check.add_argument("file", type=Path)
    check.set_defaults(handler=_check_config)

    demo = subparsers.add_parser(
        "demo", help="the paper's experiment through the whole daemon stack, simulated",
        description="Runs the daemon (production drivers, axis, loop) against the "
                    "in-process simulated rig: moves of 100, 300 and 500 mm at 100 mm/min, "
                    "in accelerated virtual time unless --realtime.")
    demo.add_argument("--period", type=positive_float, default=0.01, metavar="S",
                      help="loop period (default 10 ms; the paper sampled at 0.1 s; the link "
                           "needs >= 5.2 ms at 38400 baud)")
    demo.add_argument("--controller", choices=("asmc", "pid"), default="asmc")
    demo.add_argument("--preset", metavar="NAME",
                      help="controller preset (default: the tuned one nearest the period)")
    demo.add_argument("--realtime", action="store_true", help="pace with the wall clock")
    demo.add_argument("--output", type=Path, metavar="DIR",
                      help="folder for the run's log and telemetry "
                           "(default ./asmcd-demo-RUN)")
    demo.add_argument("--capture", type=Path, metavar="FILE",
                      help="also record the CAN bus (.blf, .asc or .log by suffix)")
    demo.add_argument("--json", action="store_true", help="print one JSON object")
    demo.set_defaults(handler=_demo)

    rig = subparsers.add_parser(
        "rig", help="the simulated rig as a process: valve on CAN, encoder on a pty")
    rig.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                     help="python-can interface and channel, e.g. socketcan:vcan0")
    rig.add_argument("--node-id", type=int, default=32)
    rig.add_argument("--encoder-pty", type=Path, required=True, metavar="PATH",
                     help="where to link the encoder's serial port (a pty)")
    rig.add_argument("--plant", type=Path, metavar="FILE",
                     help="TOML with rig-reference overrides (same sections)")
    rig.add_argument("--baud", type=int, default=38400)
    rig.add_argument("--start-position", type=finite_float, default=0.05, metavar="M")
    rig.add_argument("--step", type=positive_float, default=0.001, metavar="S",
                     help="plant integration period in real time (default 1 ms)")
    rig.add_argument("--status-interval", type=positive_float, default=5.0, metavar="S")
    rig.add_argument("--control-socket", type=Path, metavar="PATH",
                     help="JSON-lines socket to read the rig's state and inject encoder "
                          "faults (tests); created once the rig serves")
    rig.add_argument("--capture", type=Path, metavar="FILE",
                     help="record the CAN bus to FILE (.blf, .asc or candump .log, by suffix)")
    rig.set_defaults(handler=_rig)


def _run(args: argparse.Namespace) -> int:
    from asmcd import logs
    from asmcd.clock import MonotonicClock
    from asmcd.config import load_config
    from asmcd.daemon import open_drivers
    from asmcd.service import Service
    from asmcd.telemetry import make_run_id

    config = load_config(args.config)
    run_id = make_run_id()
    logs.configure(level=config.logging.level, fmt=config.logging.format, run_id=run_id)
    encoder, valve = open_drivers(config)
    service = Service(config, MonotonicClock(), encoder, valve, run_id=run_id)
    service.install_signal_handlers()
    service.run()
    return 0


def _check_config(args: argparse.Namespace) -> int:
    from asmcd.config import check, load_config

    config = load_config(args.file)
    for note in check(config):
        print(note)
    print(f"{args.file}: ok")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from asmcd import logs
    from asmcd.sim.demo import run_demo
    from asmcd.telemetry import make_run_id

    run_id = make_run_id()
    output: Path = args.output or Path.cwd() / f"asmcd-demo-{run_id}"
    output.mkdir(parents=True, exist_ok=True)
    logs.configure(fmt="json", path=output / "asmcd.log", run_id=run_id)
    try:
        result = run_demo(period_s=args.period, controller=args.controller,
                          preset=args.preset, realtime=args.realtime, output=output,
                          run_id=run_id, capture=args.capture)
    finally:
        logs.reset()
    summary = result.summary()
    if args.json:
        print(dumps(summary))
        return 0 if result.fault is None else 1
    print(f"asmcd demo: {result.controller} (preset {result.preset}), period "
          f"{result.period_s * 1e3:g} ms, through the production drivers and the simulated rig")
    print(f"{result.cycles} cycles, {result.sim_time_s:.1f} s of rig time in "
          f"{result.wall_time_s:.1f} s; final state {result.final_state}")
    print("tracking error = true rod position - reference (um); measured = what the "
          "encoder and estimator saw")
    print(f"{'move':>4} {'from mm':>8} {'to mm':>7} {'mm/min':>7} {'max|e|':>8} {'rms':>7} "
          f"{'final':>7} {'meas max':>9}")
    for m in result.moves:
        tag = "" if m.is_paper_move else "  (return)"
        print(f"{m.index:4d} {m.from_m * 1e3:8.1f} {m.to_m * 1e3:7.1f} "
              f"{m.speed_m_per_s * 6e4:7.1f} {m.max_abs_error_m * 1e6:8.1f} "
              f"{m.rms_error_m * 1e6:7.1f} {m.final_abs_error_m * 1e6:7.1f} "
              f"{m.max_abs_measured_error_m * 1e6:9.1f}{tag}")
    if result.fault:
        print(f"FAULT: {result.fault['code']}: {result.fault['reason']}")
    print(f"log and telemetry: {output}")
    return 0 if result.fault is None else 1


def _rig(args: argparse.Namespace) -> int:
    from asmcd import logs
    from asmcd.capture import CanCapture
    from asmcd.sim.params import load_rig_params
    from asmcd.sim.plant import make_plant
    from asmcd.sim.rig import RealtimeRig, RigControlServer

    interface, sep, channel = args.can.partition(":")
    if not sep or not interface or not channel:
        raise ConfigError("--can", f"expected INTERFACE:CHANNEL, got {args.can!r}")
    capture = (CanCapture(args.capture, interface=interface, channel=channel)
               if args.capture is not None else None)
    logs.configure(fmt="auto")
    log = structlog.get_logger("asmcd.rig")
    params = load_rig_params(path=args.plant) if args.plant else load_rig_params()
    plant = make_plant("hydraulic", params, seed=1)
    # one step before the devices come up: a compiled plant is compiled (or loaded
    # from its cache) now, not while the daemon is already waiting for the valve
    plant.reset(args.start_position)
    plant.advance(0.0, args.step)
    plant.reset(args.start_position)
    rig = RealtimeRig(plant, can_interface=interface, can_channel=channel,
                      node_id=args.node_id, encoder_pty=str(args.encoder_pty),
                      baud=args.baud, step_s=args.step)

    def stop(signum: int, frame: FrameType | None) -> None:
        rig.stop()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    log.info("rig_started", can=args.can, node_id=args.node_id,
             encoder_pty=str(args.encoder_pty), baud=args.baud, step_s=args.step,
             start_position_m=args.start_position)
    import threading

    done = threading.Event()

    def report() -> None:
        while not done.wait(args.status_interval):
            log.info("rig_status", **rig.status())

    reporter = threading.Thread(target=report, daemon=True)
    reporter.start()
    if capture is not None:
        capture.start()
    control = (RigControlServer(args.control_socket, rig)
               if args.control_socket is not None else None)
    try:
        if control is not None:
            control.start()
        rig.run()
    finally:
        done.set()
        if control is not None:
            control.close()
        log.info("rig_stopped", **rig.status())
        if capture is not None:
            capture.stop()
        rig.close()
    print("rig stopped", file=sys.stderr)
    return 0
