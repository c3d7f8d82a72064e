"""make_plant, the two kernel backends, and the encoder model."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmcd.errors import ConfigError
from asmcd.sim import _kernel as k
from asmcd.sim.hydraulic import HydraulicPlant
from asmcd.sim.params import apply_overrides, load_rig_params
from asmcd.sim.plant import EncoderModel, PaperPlant, make_plant

P = load_rig_params()


def _command(t: float) -> float:
    return 0.03 * math.sin(2 * math.pi * 1.3 * t) + (0.4 if 0.3 < t < 0.35 else 0.0) - (
        1.5 if 0.6 < t < 0.62 else 0.0)


def test_python_and_numba_backends_give_the_same_trajectory() -> None:
    params = apply_overrides(P, {"valve": {"overlap_fraction": 0.002,
                                           "null_bias_fraction": 0.001}})
    fast = make_plant("hydraulic", params, backend="numba")
    slow = make_plant("hydraulic", params, backend="python")
    assert isinstance(fast, HydraulicPlant) and isinstance(slow, HydraulicPlant)
    assert (fast.backend, slow.backend) == ("numba", "python")
    worst_m = worst_pa = 0.0
    for i in range(1000):
        u = _command(i * 1e-3)
        fast.advance(u, 1e-3)
        slow.advance(u, 1e-3)
        worst_m = max(worst_m, abs(fast.position_m - slow.position_m))
        worst_pa = max(worst_pa, *(abs(a - b) for a, b in zip(fast.pressures_pa,
                                                              slow.pressures_pa, strict=True)))
    assert abs(fast.position_m - 0.3) > 1e-3  # it went somewhere
    assert worst_m < 1e-9
    assert worst_pa < 1e-2


def test_missing_numba_falls_back_to_python_with_a_warning_naming_why(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(k, "NUMBA_IMPORT_ERROR", ImportError("No module named 'numba'"))
    with pytest.warns(RuntimeWarning, match="No module named 'numba'"):
        plant = make_plant("hydraulic", P, backend="numba")
    assert isinstance(plant, HydraulicPlant)
    assert plant.backend == "python"
    plant.advance(0.1, 1e-3)
    assert plant.velocity_m_per_s > 0.0


def test_python_backend_does_not_warn() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_plant("hydraulic", P, backend="python")


@pytest.mark.parametrize(
    ("model", "options", "key"),
    [
        ("hydrualic", {}, "model"),
        ("hydraulic", {"ideal": True}, "ideal"),
        ("paper", {"max_step_s": 1e-4}, "max_step_s"),
        ("hydraulic", {"backend": "cuda"}, "backend"),
        ("paper", {"backend": "cuda"}, "backend"),
        ("paper", {"ideal": "yes"}, "ideal"),
        ("hydraulic", {"load_force_n": math.nan}, "load_force_n"),
    ],
)
def test_make_plant_rejects_unknown_model_and_options_naming_them(
        model: str, options: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_plant(model, P, **options)
    assert info.value.key == key


def test_make_plant_builds_each_model() -> None:
    assert isinstance(make_plant("paper", P, ideal=True), PaperPlant)
    assert isinstance(make_plant("hydraulic", P), HydraulicPlant)


@given(position_m=st.floats(-1.0, 1.0), resolution_m=st.sampled_from([5e-6, 1e-6, 2e-5]))
def test_quantisation_is_exact(position_m: float, resolution_m: float) -> None:
    encoder = EncoderModel(apply_overrides(P, {"encoder": {"resolution_m": resolution_m}}).encoder)
    measured = encoder.read(position_m)
    counts = measured / resolution_m
    assert counts == pytest.approx(round(counts), abs=1e-6)
    assert abs(measured - position_m) <= 0.5 * resolution_m * (1 + 1e-9)
    assert measured == math.floor(position_m / resolution_m + 0.5) * resolution_m


def test_noise_counts_are_integers_within_the_bound_and_use_the_whole_range() -> None:
    params = apply_overrides(P, {"encoder": {"noise_counts": 3}}).encoder
    encoder = EncoderModel(params, seed=1)
    offsets = np.array([round(encoder.read(0.1) / 5e-6) - round(0.1 / 5e-6)
                        for _ in range(10000)])
    assert set(offsets.tolist()) == {-3, -2, -1, 0, 1, 2, 3}
    assert abs(offsets.mean()) < 0.1


def test_zero_noise_counts_is_pure_quantisation() -> None:
    encoder = EncoderModel(P.encoder, seed=1)
    assert {encoder.read(0.1234567) for _ in range(100)} == {
        math.floor(0.1234567 / 5e-6 + 0.5) * 5e-6}


def test_unwritable_numba_cache_compiles_without_caching(monkeypatch: pytest.MonkeyPatch) -> None:
    numba = pytest.importorskip("numba")
    calls: list[bool] = []

    def fake_njit(signature: str, cache: bool) -> Any:
        calls.append(cache)
        if cache:
            raise RuntimeError("cannot cache function 'advance': no locator available")
        return lambda func: func

    monkeypatch.setattr(numba, "njit", fake_njit)
    monkeypatch.setattr(k, "_compiled", None)
    assert k.compiled_advance() is k.advance
    assert calls == [True, False]
