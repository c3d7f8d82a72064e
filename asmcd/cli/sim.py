"""``asmcd sim``: scenarios in simulation, and the ASMC/PID comparison.

``asmcd sim`` runs one scenario lock-step in virtual time (:mod:`asmcd.sim.runner`)
and prints a short table (errors in um) or, with ``--json``, one JSON object;
``asmcd sim --compare`` runs ASMC against PID on the built-in scenarios, on their
own plant and on a changed one.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, TextIO

from asmcd.cli.common import positive_float
from asmcd.errors import ConfigError


def add_sim_parser(subparsers: Any) -> None:
    """``asmcd sim``: run a scenario in simulation, or compare ASMC with PID."""
    sim = subparsers.add_parser(
        "sim", help="run a scenario lock-step in virtual time",
        description="Run a scenario on the simulated cylinder, as fast as the CPU allows, "
                    "and report the tracking errors.")
    sim.add_argument("--scenario", metavar="NAME|PATH",
                     help="built-in scenario name or a scenario .toml file")
    sim.add_argument("--controller", choices=("asmc", "pid"),
                     help="run another controller kind than the scenario's")
    sim.add_argument("--preset", metavar="NAME", help="controller preset (gain set)")
    sim.add_argument("--period", type=positive_float, metavar="S",
                     help="controller period in seconds")
    sim.add_argument("--plant", metavar="PATH",
                     help="TOML with rig-reference keys (any subset, same sections) "
                          "laid over the scenario's plant")
    sim.add_argument("--telemetry", metavar="PATH",
                     help="write the per-cycle arrays to this .npz file")
    sim.add_argument("--delay", action="store_true", default=None,
                     help="one period of computation delay between measurement and command")
    sim.add_argument("--io", choices=("direct", "drivers"), default="direct",
                     help="direct: plant and controller joined directly (default); drivers: "
                          "the daemon stack through the device emulators (programs of moves, "
                          "periods the encoder link can feed)")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument("--compare", action="store_true",
                     help="ASMC vs PID on every built-in scenario (or on --scenario), "
                          "nominal and on a changed plant")
    sim.add_argument("--list", action="store_true", help="list the built-in scenarios")
    sim.set_defaults(handler=_sim)


# ---------------------------------------------------------------------------
# asmcd sim
# ---------------------------------------------------------------------------

def _sim(args: argparse.Namespace) -> int:
    from asmcd.sim import scenario as scenario_mod

    if args.list:
        return _list_scenarios(sys.stdout)
    rig_overrides = (scenario_mod.load_rig_overrides(args.plant)
                     if args.plant is not None else None)
    if args.compare:
        return _compare(args, rig_overrides)
    if args.scenario is None:
        raise ConfigError("--scenario", "give a built-in name or a path (see --list)")
    return _run_one(args, rig_overrides)


def _list_scenarios(out: TextIO) -> int:
    from asmcd.sim.scenario import builtin_names, load_scenario

    for name in builtin_names():
        print(f"{name:20s} {load_scenario(name).description}", file=out)
    return 0


def _run_one(args: argparse.Namespace, rig_overrides: dict[str, dict[str, Any]] | None) -> int:
    from asmcd.sim.runner import run_scenario, with_controller, write_telemetry
    from asmcd.sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.controller is not None:
        scenario = with_controller(scenario, args.controller)
    scenario = scenario.with_changes(preset=args.preset, period_s=args.period,
                                     computation_delay=args.delay, rig_overrides=rig_overrides)
    if args.io == "drivers":
        from asmcd.sim.demo import run_scenario_through_drivers

        if args.telemetry is not None:
            raise ConfigError("--telemetry", "the drivers path writes telemetry like the "
                                             "daemon: use asmcd demo --output")
        from asmcd import logs

        # the daemon's log lines go to stderr (warnings and up), stdout stays the report
        logs.configure(level="warning", fmt="console", stream=sys.stderr)
        try:
            summary = run_scenario_through_drivers(scenario)
        finally:
            logs.reset()
        if args.json:
            print(json.dumps(summary))
        else:
            _print_run(summary, sys.stdout)
        return 0
    result = run_scenario(scenario, telemetry=args.telemetry is not None)
    if args.telemetry is not None:
        write_telemetry(result, args.telemetry)
    if args.json:
        print(json.dumps(result.summary()))
    else:
        _print_run(result.summary(), sys.stdout)
        if args.telemetry is not None:
            print(f"telemetry: {args.telemetry}")
    return 0


def _um(value_m: float) -> str:
    return f"{value_m * 1e6:10.1f}"


def _print_run(s: dict[str, Any], out: TextIO) -> None:
    delay = "on" if s["computation_delay"] else "off"
    print(f"{s['scenario']}: {s['controller']} (preset {s['preset']}), {s['plant']} plant, "
          f"period {s['period_s'] * 1e3:g} ms, delay {delay}, io {s['io']}", file=out)
    print(f"{s['cycles']} cycles, {s['sim_time_s']:.1f} s simulated in "
          f"{s['wall_time_s']:.2f} s ({s['real_time_factor']:.0f}x real time)", file=out)
    print(f"{'move':>5} {'to mm':>8} {'max|e| um':>10} {'rms e um':>10} {'final um':>10} "
          f"{'max|u|':>7} {'sat %':>6}", file=out)
    rows = [(str(m["index"]), f"{m['to_m'] * 1e3:8.1f}", m) for m in s["moves"]]
    rows.append(("all", f"{'':8s}", s))
    for label, to_mm, m in rows:
        print(f"{label:>5} {to_mm} {_um(m['max_abs_error_m'])} {_um(m['rms_error_m'])} "
              f"{_um(m['final_abs_error_m'])} {m['max_abs_command']:7.3f} "
              f"{m['saturated_fraction'] * 100:6.1f}", file=out)
    if s["params_final"]:
        estimates = ", ".join(f"{k} {v:.4g}" for k, v in s["params_final"].items())
        print(f"final estimates: {estimates}", file=out)


def _compare(args: argparse.Namespace, rig_overrides: dict[str, dict[str, Any]] | None) -> int:
    from asmcd.sim.runner import CHANGED_PLANT, compare
    from asmcd.sim.scenario import builtin_names, load_scenario

    for flag, value in (("--controller", args.controller), ("--preset", args.preset),
                        ("--telemetry", args.telemetry)):
        if value is not None:
            raise ConfigError(flag, "not with --compare (it runs both controllers with "
                                    "their own presets)")
    names = [args.scenario] if args.scenario is not None else builtin_names()
    scenarios = [load_scenario(name).with_changes(period_s=args.period,
                                                  computation_delay=args.delay)
                 for name in names]
    rows: list[dict[str, Any]] = []
    if not args.json:
        print(f"changed plant: {CHANGED_PLANT}")
        print(_COMPARE_HEADER)
    for scenario in scenarios:
        for changed in (False, True):
            row = compare(scenario, changed_plant=changed, rig_overrides=rig_overrides).summary()
            rows.append(row)
            if not args.json:
                print(_compare_row(row), flush=True)
    if args.json:
        print(json.dumps({"changed_plant": CHANGED_PLANT, "rows": rows}))
    return 0


_COMPARE_HEADER = (f"{'scenario':20s} {'plant':8s} "
                   f"{'max|e| um ASMC':>14} {'PID':>9} {'rms e um ASMC':>14} {'PID':>9} "
                   f"{'final um ASMC':>14} {'PID':>9}  PID/ASMC max rms final")


def _compare_row(row: dict[str, Any]) -> str:
    a, p, r = row["asmc"], row["pid"], row["pid_over_asmc"]
    cells = []
    for name in ("max_abs_error_m", "rms_error_m", "final_abs_error_m"):
        cells.append(f"{a[name] * 1e6:14.1f} {p[name] * 1e6:9.1f}")
    ratios = " ".join(f"{r[name]:5.3g}" for name in
                      ("max_abs_error_m", "rms_error_m", "final_abs_error_m"))
    return f"{row['scenario']:20s} {row['plant']:8s} {' '.join(cells)}  {ratios}"
