"""Plant speed and sanity figures (measured, printed; nothing asserted).

    cd /work/main && PYTHONPATH=. /work/venv/bin/python benchmarks/bench_plant.py [--quick]

Speed: microseconds per ``advance(u, 1e-3)`` per backend for three regimes (rod
at rest, steady 100 mm/min, a pulsed command that keeps crossing v = 0), numba's
cold compile time and the time to load the cached kernel in a fresh process.
Sanity: steady velocity at full and at 1 % spool opening, oil-column natural
frequency at mid-stroke (formula and step response), the spool opening for
100 mm/min, and the tracking-error ripple of a naive proportional loop.
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time

import numpy as np

from asmcd.sim import _kernel as k
from asmcd.sim.hydraulic import HydraulicPlant, natural_frequency_rad_per_s
from asmcd.sim.params import RigParams, apply_overrides, load_rig_params
from asmcd.sim.plant import make_plant

P = load_rig_params()


def _hydraulic(backend: str = "numba", params: RigParams = P) -> HydraulicPlant:
    plant = make_plant("hydraulic", params, backend=backend)
    assert isinstance(plant, HydraulicPlant)
    return plant


def _pulses(t: float) -> float:
    return (0.02 * math.sin(2 * math.pi * t) + (0.3 if 0.5 < (t % 2.5) < 0.6 else 0.0)
            - (0.5 if 1.2 < (t % 2.5) < 1.25 else 0.0))


def us_per_advance(backend: str, regime: str, n: int, repeats: int) -> float:
    """Median over ``repeats`` of the mean wall time of ``n`` advance(u, 1e-3) calls."""
    results = []
    for _ in range(repeats):
        plant = _hydraulic(backend)
        plant.reset(0.05)
        if regime == "rest":
            commands = [0.0] * n
        elif regime == "100mm/min":
            commands = [0.0068] * n
            for _ in range(1000):
                plant.advance(0.0068, 1e-3)
        else:
            commands = [_pulses(i * 1e-3) for i in range(n)]
        advance = plant.advance
        t0 = time.perf_counter()
        for u in commands:
            advance(u, 1e-3)
        results.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(results)


def cold_compile_s() -> float:
    t0 = time.perf_counter()
    k.compiled_advance(cache=False)
    return time.perf_counter() - t0


def cached_load_s() -> float:
    """First make_plant in a fresh interpreter, minus the import of the package."""
    code = ("import time; from asmcd.sim import _kernel, hydraulic; t=time.perf_counter(); "
            "_kernel.compiled_advance(); print(time.perf_counter()-t)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True)
    return float(out.stdout.strip())


def steady_velocity(u: float, duration_s: float, params: RigParams = P) -> float:
    plant = _hydraulic(params=params)
    plant.reset(0.05)
    for _ in range(round(duration_s / 1e-3)):
        plant.advance(u, 1e-3)
    return plant.velocity_m_per_s


def opening_for(speed_m_per_s: float, duration_s: float) -> float:
    lo, hi = 0.0, 0.05
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if steady_velocity(mid, duration_s) < speed_m_per_s else (lo, mid)
    return 0.5 * (lo + hi)


def ring_frequency_rad_per_s() -> tuple[float, float]:
    plant = _hydraulic()
    plant.reset(0.25)
    for _ in range(500):
        plant.advance(0.2, 1e-3)
    x_mid = plant.position_m
    v = np.empty(1000)
    for i in range(v.size):
        plant.advance(0.21, 1e-4)
        v[i] = plant.velocity_m_per_s
    dv = v - v[-200:].mean()
    crossings = np.flatnonzero(np.sign(dv[1:]) != np.sign(dv[:-1]))
    return math.pi / (np.diff(crossings[1:7]).mean() * 1e-4), x_mid


def p_loop_ripple_um(speed_m_per_s: float, kp_per_m: float, resolution_m: float,
                     duration_s: float = 6.0) -> tuple[float, float]:
    """(peak-to-peak error ripple, mean error) in the second half of a ramp, in um."""
    params = apply_overrides(P, {"encoder": {"resolution_m": resolution_m}})
    plant = _hydraulic(params=params)
    plant.reset(0.1)
    n = round(duration_s / 1e-3)
    err = np.empty(n)
    for i in range(n):
        x_d = 0.1 + speed_m_per_s * i * 1e-3
        err[i] = plant.position_m - x_d
        plant.advance(kp_per_m * (x_d - plant.measured_position_m()), 1e-3)
    tail = err[n // 2:]
    return float(np.ptp(tail) * 1e6), float(tail.mean() * 1e6)


def paper_p_loop_ripple_um(speed_m_per_s: float, k_n_per_m: float) -> float:
    plant = make_plant("paper", P)
    plant.reset(0.1)
    n = 40000
    err = np.empty(n)
    for i in range(n):
        x_d = 0.1 + speed_m_per_s * i * 1e-4
        err[i] = plant.position_m - x_d
        plant.advance(k_n_per_m * (x_d - plant.position_m), 1e-4)
    return float(np.ptp(err[n // 2:]) * 1e6)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls, no sanity part")
    args = parser.parse_args()
    n_fast, n_slow, repeats = (20000, 300, 3) if args.quick else (100000, 2000, 5)

    _hydraulic()  # compile or load the kernel before timing
    print("speed (median of repeats; us per advance(u, 1e-3), 10 RK4 substeps)")
    for regime in ("rest", "100mm/min", "pulsed"):
        fast = us_per_advance("numba", regime, n_fast, repeats)
        slow = us_per_advance("python", regime, n_slow, max(1, repeats // 2))
        print(f"  {regime:10s} numba {fast:7.2f} us   python {slow:8.1f} us   "
              f"ratio {slow / fast:5.0f}x")
    print(f"  numba cold compile      {cold_compile_s():6.2f} s")
    print(f"  numba cached load       {cached_load_s():6.2f} s (fresh process)")
    rig_s = 305.0
    fast = us_per_advance("numba", "100mm/min", n_fast, repeats)
    print(f"  305 s of rig time at 1 kHz: plant alone {rig_s * 1e3 * fast * 1e-6:5.2f} s")
    if args.quick:
        return

    print("sanity (reference rig)")
    v_full = steady_velocity(1.0, 0.5)
    v_1pc = steady_velocity(0.01, 20.0)
    print(f"  steady velocity, spool 100 %: {v_full * 1e3:7.1f} mm/s")
    print(f"  steady velocity, spool   1 %: {v_1pc * 1e3:7.3f} mm/s "
          f"({v_1pc * 6e4:5.1f} mm/min, after 20 s)")
    print(f"  spool opening for 100 mm/min: {opening_for(1 / 600, 10.0) * 100:6.3f} %")
    ring, x_mid = ring_frequency_rad_per_s()
    print(f"  oil column at x = {x_mid:.3f} m: step response {ring:6.1f} rad/s, formula "
          f"{natural_frequency_rad_per_s(P, x_mid):6.1f} rad/s; cap end "
          f"{natural_frequency_rad_per_s(P, 0.0):6.1f}, rod end "
          f"{natural_frequency_rad_per_s(P, P.cylinder.stroke_m):6.1f} rad/s")
    print("  naive P loop u = kp (x_d - x_meas) on a ramp, 1 kHz: error ripple p-p / mean")
    for speed in (1 / 600, 0.01):
        for kp in (120.0, 400.0):
            for res in (5e-6, 1e-6):
                ripple, mean = p_loop_ripple_um(speed, kp, res)
                print(f"    {speed * 1e3:5.2f} mm/s, kp {kp:3.0f}/m, {res * 1e6:.0f} um encoder: "
                      f"{ripple:6.1f} um p-p, mean {mean:7.1f} um")
    for speed in (1 / 600, 0.01):
        print(f"  paper plant, force P loop k = 9.2e6 N/m (~ oil stiffness), "
              f"{speed * 1e3:5.2f} mm/s: {paper_p_loop_ripple_um(speed, 9.2e6):5.1f} um p-p")


if __name__ == "__main__":
    main()
