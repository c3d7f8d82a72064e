"""Check the tuned controller presets against the targets of issue 2 on the hydraulic plant.

Runs the built-in scenarios lock-step through the experiment runner (the same code
path as ``asmcd sim``), ASMC and PID each with its own preset for the period, on the
nominal reference rig and on the changed plant (mass x3, Coulomb and breakaway
friction x2, valve overlap 0.005 and null bias 0.002), and prints one row per run:
max / final error of the TRUE plant position minus x_d, the target, and the ratio
ASMC / PID. Usage (from the repository root)::

    PYTHONPATH=. python benchmarks/tune_control.py            # everything, ~2 min
    PYTHONPATH=. python benchmarks/tune_control.py --quick    # 100 mm moves, fast, sine
    PYTHONPATH=. python benchmarks/tune_control.py --jobs 2
    PYTHONPATH=. python benchmarks/tune_control.py --delay    # command one period late
    PYTHONPATH=. python benchmarks/tune_control.py --set 1ms.friction_rate=2000
    PYTHONPATH=. python benchmarks/tune_control.py --speed    # us per update(), no plant

``--set`` changes a field of ``TUNING_1MS`` / ``TUNING_100MS`` (asmcd.control.presets)
for the run, ``--pid-set hydraulic_ratio=8`` a field of the PID rule (``PidRule``), to
explore; the presets themselves change only by editing that file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from asmcd.control import presets
from asmcd.sim.runner import changed_plant_overrides, run_scenario
from asmcd.sim.scenario import load_scenario

# (label, scenario, preset for both kinds, max target m, final target m, in --quick)
CASES: list[tuple[str, str, str, float, float, bool]] = [
    ("100mm@1ms", "paper-100mm-1khz", "tuned-1ms", 10e-6, 5e-6, True),
    ("300mm@1ms", "paper-300mm-1khz", "tuned-1ms", 10e-6, 5e-6, False),
    ("500mm@1ms", "paper-500mm-1khz", "tuned-1ms", 10e-6, 5e-6, False),
    ("fast-100mm", "fast-100mm", "tuned-1ms", 60e-6, 0.0, True),
    ("sine-20mm", "sine-20mm", "tuned-1ms", 200e-6, 0.0, True),
    ("deadband-300mm", "deadband-300mm", "tuned-1ms", 40e-6, 0.0, False),
    ("100mm@100ms", "paper-100mm", "tuned-100ms", 50e-6, 0.0, True),
    ("300mm@100ms", "paper-300mm", "tuned-100ms", 50e-6, 0.0, False),
    ("500mm@100ms", "paper-500mm", "tuned-100ms", 50e-6, 0.0, False),
]


def _apply_sets(sets: list[str]) -> None:
    rule = presets.PidRule()
    for item in sets:
        target, _, value = item.partition("=")
        if target.startswith("pid."):
            rule = dataclasses.replace(rule, **{target[4:]: float(value)})
            continue
        period, _, field = target.partition(".")
        name = {"1ms": "TUNING_1MS", "100ms": "TUNING_100MS"}[period]
        tuning = getattr(presets, name)
        setattr(presets, name, dataclasses.replace(tuning, **{field: float(value)}))
    presets.PRESETS["asmc"] = presets._asmc_presets()
    presets.PRESETS["pid"] = {
        name: dataclasses.replace(preset, values=presets.pid_gains(preset.nominal_period_s,
                                                                   rule=rule))
        for name, preset in presets.PRESETS["pid"].items()}


def _run(job: tuple[str, str, str, bool, list[str], bool]) -> dict[str, Any]:
    label, name, preset, changed, sets, delay = job
    _apply_sets(sets)
    row: dict[str, Any] = {"case": label, "plant": "changed" if changed else "nominal"}
    for kind in ("asmc", "pid"):
        scenario = load_scenario(name)
        scenario = dataclasses.replace(
            scenario, controller=dataclasses.replace(scenario.controller, kind=kind,
                                                     preset=preset, overrides={}))
        if changed:
            scenario = scenario.with_changes(rig_overrides=changed_plant_overrides(scenario))
        if delay:
            scenario = scenario.with_changes(computation_delay=True)
        result = run_scenario(scenario)
        row[kind] = {"max_um": result.overall.max_abs_error_m * 1e6,
                     "final_um": result.overall.final_abs_error_m * 1e6,
                     "rms_um": result.overall.rms_error_m * 1e6,
                     "wall_s": result.wall_time_s, "params_final": result.params_final}
    return row


def speed(cycles: int = 200_000) -> None:
    """Microseconds per call of the hot-path methods (best of 5 runs of ``cycles`` calls)."""
    import math
    import time

    from asmcd.control import make_controller
    from asmcd.estimate import VelocityEstimator

    def best(fn: Any) -> float:
        times = []
        for _ in range(5):
            started = time.perf_counter()
            fn()
            times.append(time.perf_counter() - started)
        return min(times) / cycles * 1e6

    def drive(controller: Any) -> Any:
        update = controller.update

        def loop() -> None:
            for k in range(cycles):
                t = k * 1e-3
                update(0.1 + 0.02 * math.sin(t), 0.02 * math.cos(t), -0.02 * math.sin(t),
                       0.1 + 0.02 * math.sin(t) + 1e-6, 0.02 * math.cos(t))
        return loop

    def baseline() -> None:
        for k in range(cycles):
            t = k * 1e-3
            (0.1 + 0.02 * math.sin(t), 0.02 * math.cos(t), -0.02 * math.sin(t),
             0.1 + 0.02 * math.sin(t) + 1e-6, 0.02 * math.cos(t))

    est = VelocityEstimator(1e-3, 5e-6)
    est.reset(0.1)

    def estimate() -> None:
        update = est.update
        for k in range(cycles):
            update(0.1 + 1e-6 * k, k * 1e-3)

    loop_us = best(baseline)
    print(f"argument generation {loop_us:.3f} us per cycle (subtracted below)")
    for kind in ("asmc", "pid"):
        print(f"{kind} update: {best(drive(make_controller(kind, 1e-3))) - loop_us:.3f} us")
    print(f"estimator update: {best(estimate):.3f} us")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--nominal-only", action="store_true")
    parser.add_argument("--set", action="append", default=[], metavar="PERIOD.FIELD=VALUE")
    parser.add_argument("--pid-set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--delay", action="store_true",
                        help="one period of computation delay in every run")
    parser.add_argument("--speed", action="store_true", help="time the hot-path calls only")
    args = parser.parse_args()
    if args.speed:
        speed()
        return 0
    args.set += [f"pid.{item}" for item in args.pid_set]
    _apply_sets(args.set)
    targets = {label: (max_m, final_m) for label, _, _, max_m, final_m, _ in CASES}
    jobs = [(label, name, preset, changed, args.set, args.delay)
            for label, name, preset, _, _, quick in CASES if quick or not args.quick
            for changed in ((False,) if args.nominal_only else (False, True))]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(_run, jobs))
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'case':15s} {'plant':8s} {'ASMC max':>9s} {'final':>6s} {'PID max':>8s} "
          f"{'final':>6s} {'A/P':>5s}  target     verdict")
    failures = 0
    for row in rows:
        a, p = row["asmc"], row["pid"]
        ratio = a["max_um"] / p["max_um"]
        max_t, final_t = targets[row["case"]]
        if row["plant"] == "nominal":
            ok = a["max_um"] <= max_t * 1e6 and (final_t == 0.0 or a["final_um"] <= final_t * 1e6)
            ok = ok and ratio <= 1.1
            target = f"<={max_t * 1e6:g}" + (f"/{final_t * 1e6:g}" if final_t else "")
        else:
            ok = ratio < 1.0
            target = "A < P"
        failures += not ok
        print(f"{row['case']:15s} {row['plant']:8s} {a['max_um']:9.1f} {a['final_um']:6.1f} "
              f"{p['max_um']:8.1f} {p['final_um']:6.1f} {ratio:5.2f}  {target:9s}  "
              f"{'ok' if ok else 'MISS'}")
    print(f"{failures} miss(es)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
