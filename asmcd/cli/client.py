"""Clients of the command socket: ``asmcd status | enable | disable | move | program | ...``.

Each sends one request (:mod:`asmcd.commands`) to the daemon's socket
(``--socket``, default ``/run/asmcd/asmcd.sock``) and prints the answer; a refusal
is printed on stderr with exit code 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from asmcd.cli.common import dumps, finite_float, positive_float
from asmcd.commands import send_command
from asmcd.errors import ConfigError
from asmcd.tables import Table, load_toml
from asmcd.trajectory import read_move

DEFAULT_SOCKET = Path("/run/asmcd/asmcd.sock")

_SIMPLE = {
    "enable": ("enable", "enable the axis: hold the measured position"),
    "disable": ("disable", "disable the axis: valve to its safe state"),
    "stop": ("stop", "decelerate to rest along a ramp, then hold"),
    "quick-stop": ("quick_stop", "hold the measured position now"),
    "reset": ("reset", "clear a latched fault once its cause is gone"),
    "reset-adaptation": ("reset_adaptation", "adaptive estimates back to the preset's"),
}


def _socket_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", type=Path, default=DEFAULT_SOCKET,
                        help=f"the daemon's command socket (default {DEFAULT_SOCKET})")


def add_client_parsers(subparsers: Any) -> None:
    status = subparsers.add_parser("status", help="the daemon's state, position, faults, timing")
    _socket_arg(status)
    status.add_argument("--json", action="store_true", help="print the whole status as JSON")
    status.set_defaults(handler=_status)
    for verb, (cmd, text) in _SIMPLE.items():
        sub = subparsers.add_parser(verb, help=text)
        _socket_arg(sub)
        sub.set_defaults(handler=_simple, request={"cmd": cmd})
    move = subparsers.add_parser("move", help="move to an absolute position")
    _socket_arg(move)
    move.add_argument("--to", type=finite_float, required=True, metavar="M",
                      help="target position in metres")
    how = move.add_mutually_exclusive_group(required=True)
    how.add_argument("--speed", type=positive_float, metavar="M_PER_S",
                     help="average speed in m/s")
    how.add_argument("--duration", type=positive_float, metavar="S", help="duration in s")
    move.add_argument("--profile", choices=("cubic", "quintic"), default="cubic")
    move.set_defaults(handler=_move)
    program = subparsers.add_parser(
        "program", help="run a program of moves from a TOML file ([[moves]] tables)")
    _socket_arg(program)
    program.add_argument("file", type=Path,
                         help="[[moves]] with to_m, average_speed_m_per_s or duration_s, "
                              "profile, dwell_s")
    program.set_defaults(handler=_program)


def _simple(args: argparse.Namespace) -> int:
    result = send_command(args.socket, args.request)
    print(f"{args.command}: ok, axis {result['state']}")
    return 0


def _move(args: argparse.Namespace) -> int:
    request: dict[str, Any] = {"cmd": "move", "to_m": args.to, "profile": args.profile}
    if args.speed is not None:
        request["speed_m_per_s"] = args.speed
    else:
        request["duration_s"] = args.duration
    result = send_command(args.socket, request)
    print(f"move to {args.to:.6f} m: accepted, axis {result['state']}")
    return 0


def program_request(path: Path) -> dict[str, Any]:
    """A ``program`` request from a TOML file of ``[[moves]]`` (checked locally first)."""
    root = Table(load_toml(path, "program"))
    moves = [read_move(t) for t in root.tables("moves")]
    root.finish()
    if not moves:
        raise ConfigError("moves", f"{path} has no [[moves]]")
    return {"cmd": "program", "moves": [
        {"to_m": m.to_m, "profile": m.profile, "dwell_s": m.dwell_s,
         **({"speed_m_per_s": m.average_speed_m_per_s} if m.average_speed_m_per_s is not None
            else {"duration_s": m.duration_s})} for m in moves]}


def _program(args: argparse.Namespace) -> int:
    request = program_request(args.file)
    result = send_command(args.socket, request)
    print(f"program of {len(request['moves'])} moves: accepted, axis {result['state']}")
    return 0


def _status(args: argparse.Namespace) -> int:
    status = send_command(args.socket, {"cmd": "status"})
    if args.json:
        print(dumps(status))
        return 0
    out = sys.stdout
    print(f"state      {status['state']}", file=out)
    fault = status.get("fault")
    if fault:
        print(f"fault      {fault['code']}: {fault['reason']}", file=out)
    def mm(key: str) -> str:
        value = status.get(key)
        return "-" if value is None else f"{value * 1e3:.4f} mm"
    print(f"position   {mm('position_m')}   reference {mm('x_d_m')}", file=out)
    print(f"following  {mm('following_error_m')}   peak {mm('peak_following_error_m')}",
          file=out)
    timing = status.get("timing", {})
    if timing:
        def ms(key: str) -> str:
            value = timing.get(key)
            return "-" if value is None else f"{value * 1e3:.3f}"
        print(f"lateness   p50 {ms('lateness_p50_s')} p99 {ms('lateness_p99_s')} "
              f"max {ms('lateness_max_s')} ms; exec p50 {ms('exec_p50_s')} "
              f"p99 {ms('exec_p99_s')} max {ms('exec_max_s')} ms; "
              f"overruns {timing.get('overruns')}", file=out)
    valve = status.get("valve", {})
    print(f"valve      {valve.get('state')}" + (f", fault: {valve['fault']}"
                                                if valve.get("fault") else ""), file=out)
    encoder = status.get("encoder", {})
    print(f"encoder    {encoder.get('status')}, frames good {encoder.get('frames_good')} "
          f"bad {encoder.get('frames_bad')} timeouts {encoder.get('timeouts')}", file=out)
    params = status.get("params") or {}
    if params:
        print("estimates  " + ", ".join(f"{k} {v:.4g}" for k, v in params.items()), file=out)
    return 0
