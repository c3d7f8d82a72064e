"""How fast the lock-step runner goes, and where a cycle's time goes.

Usage (from the repository root)::

    PYTHONPATH=. /work/venv/bin/python benchmarks/bench_sim.py [--scenario NAME] [--repeat N]
                                                                [--profile] [--parts]

Prints, for the scenario (default ``paper-500mm-1khz``, 305 000 cycles), the wall
time of the run loop (``time.perf_counter`` around it, as ``asmcd sim`` reports),
the real-time factor and the cost per cycle, best of ``--repeat`` runs. ``--parts``
times each call of the cycle body in isolation (the same objects, the same number
of calls); ``--profile`` runs once under cProfile and prints the top entries.
Figures are measurements on this machine, not assertions: nothing here fails.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

from asmcd.sim.runner import build_rig, run_rig
from asmcd.sim.scenario import load_scenario


def bench_run(name: str, repeat: int, telemetry: bool) -> None:
    best = float("inf")
    cycles = 0
    sim_time_s = 0.0
    for _ in range(repeat):
        result = run_rig(build_rig(load_scenario(name)), telemetry=telemetry)
        best = min(best, result.wall_time_s)
        cycles, sim_time_s = result.cycles, result.sim_time_s
    mode = "with telemetry" if telemetry else "metrics only"
    print(f"{name} ({mode}): {cycles} cycles, {sim_time_s:.1f} s simulated, "
          f"best wall {best:.2f} s of {repeat}, real-time factor {sim_time_s / best:.0f}, "
          f"{best / cycles * 1e6:.1f} us per cycle")


def bench_parts(name: str) -> None:
    """Each call of the cycle body alone, over a recorded run's inputs."""
    rig = build_rig(load_scenario(name))
    result = run_rig(rig, telemetry=True)
    tm = result.telemetry
    n = result.cycles
    period_s = rig.period_s
    t = tm["t_s"].tolist()
    x_meas = tm["x_meas_m"].tolist()
    x_est = tm["x_est_m"].tolist()
    v_est = tm["v_est_m_per_s"].tolist()
    x_d, v_d, a_d = tm["x_d_m"].tolist(), tm["v_d_m_per_s"].tolist(), tm["a_d_m_per_s2"].tolist()
    u = tm["u_applied"].tolist()
    parts: dict[str, float] = {}

    sample = rig.reference.sample
    began = time.perf_counter()
    for k in range(n):
        sample(t[k])
    parts["reference.sample"] = time.perf_counter() - began

    rig.estimator.reset(x_meas[0])
    update = rig.estimator.update
    began = time.perf_counter()
    for k in range(n):
        update(x_meas[k], t[k])
    parts["estimator.update"] = time.perf_counter() - began

    rig.controller.reset()
    rig.controller.reset_params()
    ctrl = rig.controller.update
    began = time.perf_counter()
    for k in range(n):
        ctrl(x_d[k], v_d[k], a_d[k], x_est[k], v_est[k])
    parts["controller.update"] = time.perf_counter() - began

    plant = rig.plant
    plant.reset(rig.scenario.start_position_m)
    advance = plant.advance
    began = time.perf_counter()
    for k in range(n):
        advance(u[k], period_s)
    parts["plant.advance"] = time.perf_counter() - began

    measure = plant.measured_position_m
    began = time.perf_counter()
    for _ in range(n):
        measure()
        plant.position_m  # noqa: B018
    parts["plant.measured + position"] = time.perf_counter() - began

    began = time.perf_counter()
    for _ in range(n):
        pass
    parts["empty loop"] = time.perf_counter() - began

    total = result.wall_time_s
    print(f"per cycle, {n} cycles (run loop: {total / n * 1e6:.2f} us):")
    for label, seconds in parts.items():
        print(f"  {label:28s} {seconds / n * 1e6:6.2f} us  ({seconds / total * 100:4.0f} %)")


def profile(name: str) -> None:
    rig = build_rig(load_scenario(name))
    profiler = cProfile.Profile()
    profiler.enable()
    run_rig(rig)
    profiler.disable()
    pstats.Stats(profiler).sort_stats("tottime").print_stats(12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-500mm-1khz")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--telemetry", action="store_true", help="also time a telemetry run")
    parser.add_argument("--parts", action="store_true")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    bench_run(args.scenario, args.repeat, telemetry=False)
    if args.telemetry:
        bench_run(args.scenario, 1, telemetry=True)
    if args.parts:
        bench_parts(args.scenario)
    if args.profile:
        profile(args.scenario)


if __name__ == "__main__":
    main()
