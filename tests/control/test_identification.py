"""The VCM identification of the paper's Sec. VI.A: RLS on the simulated VCM alone recovers
Table 1 (and changed plants) within 2 % with the sensor and current noise on."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from backend.control.identification import (
    PARAMETER_KEYS,
    IdentificationError,
    Multisine,
    RecursiveLeastSquares,
    electrical_regression,
    estimate_vcm_parameters,
    mechanical_regression,
)
from backend.scenario.identify import identify
from sim import StageParams
from sim.vcm_alone import VcmAlone

REF = StageParams.reference()
TABLE_1 = {
    "shaft_mass_kg": 0.063,
    "vcm_damping_ns_per_m": 1.778,
    "coil_inductance_h": 0.094,
    "coil_resistance_ohm": 3.657,
    "force_constant_n_per_a": 4.029,
    "back_emf_constant_vs_per_m": 4.029,
}


def scaled(**factors: float) -> StageParams:
    return REF.replace(**{key: getattr(REF, key) * f for key, f in factors.items()})


def all_scaled(factor: float) -> StageParams:
    return scaled(**dict.fromkeys(PARAMETER_KEYS, factor))


@pytest.fixture(scope="module")
def reference_result() -> dict[str, Any]:
    return identify()


def test_reference_plant_recovers_table_1_with_noise_on(reference_result: dict[str, Any]) -> None:
    result = reference_result
    assert result["run"]["current_noise_a"] == 2e-3
    assert result["run"]["sensor_noise_m"] == 2e-9
    assert result["run"]["sample_period_s"] == 1e-3
    assert set(result["identified"]) == set(TABLE_1)
    for key, value in TABLE_1.items():
        assert result["true"][key] == value
        assert result["identified"][key] == pytest.approx(value, rel=0.02), key
        assert result["relative_error"][key] == pytest.approx(
            abs(result["identified"][key] - value) / value
        )
        assert result["relative_error"][key] < 0.02


CHANGED = {
    "R +15 %, L -10 %, m +20 %": scaled(
        coil_resistance_ohm=1.15, coil_inductance_h=0.9, shaft_mass_kg=1.2
    ),
    "all +20 %": all_scaled(1.2),
    "all -20 %": all_scaled(0.8),
    "mixed +/-20 %": scaled(
        shaft_mass_kg=0.8,
        vcm_damping_ns_per_m=1.2,
        coil_inductance_h=1.2,
        coil_resistance_ohm=0.8,
        force_constant_n_per_a=1.2,
        back_emf_constant_vs_per_m=1.2,
    ),
}


@pytest.mark.parametrize("plant", CHANGED.values(), ids=CHANGED.keys())
def test_changed_plant_is_recovered_within_2_percent(plant: StageParams) -> None:
    result = identify(plant, seed=1)
    for key in PARAMETER_KEYS:
        true = getattr(plant, key)
        assert result["true"][key] == true
        assert result["identified"][key] == pytest.approx(true, rel=0.02), key
        # a changed parameter is seen as changed, not as the reference value
        if abs(true / getattr(REF, key) - 1.0) > 0.05:
            assert result["identified"][key] != pytest.approx(getattr(REF, key), rel=0.05), key


def test_without_noise_the_regression_is_exact() -> None:
    """With noise off and fine quantization, only the quadrature remains: error about 1e-5."""
    fine = REF.replace(sensor_noise_m=0.0, sensor_resolution_m=1e-15, current_resolution_a=1e-12)
    result = identify(fine, current_noise_a=0.0)
    assert max(result["relative_error"].values()) < 1e-4


def test_rls_converges_as_data_accumulate() -> None:
    plant = REF.replace(current_noise_a=2e-3)
    n = 20_000
    record = VcmAlone(plant, seed=0).run(Multisine().voltage_v(np.arange(n) * 1e-3))
    est = estimate_vcm_parameters(record.voltage_v, record.position_m, record.coil_current_a, 1e-3)
    worst = np.max(
        [np.abs(est.history[k] / getattr(plant, k) - 1.0) for k in PARAMETER_KEYS], axis=0
    )
    t = est.time_s

    def window(lo: float, hi: float) -> float:
        return float(np.mean(worst[(t >= lo) & (t < hi)]))

    assert worst[np.searchsorted(t, 0.3)] > 0.02  # a fraction of the slowest period: not enough
    assert window(1.0, 3.0) > 2.0 * window(15.0, 20.1)
    assert np.max(worst[t >= 10.0]) < 0.005
    assert worst[-1] < 0.002
    assert est.parameters == {k: est.history[k][-1] for k in PARAMETER_KEYS}


def test_rls_equals_batch_least_squares() -> None:
    rng = np.random.default_rng(3)
    phi = rng.standard_normal((500, 3)) * [1.0, 10.0, 0.1]
    theta = np.array([0.094, 3.657, 4.029])
    y = phi @ theta + 1e-3 * rng.standard_normal(500)
    history = RecursiveLeastSquares(3).fit(phi, y)
    batch = np.linalg.lstsq(phi, y, rcond=None)[0]
    np.testing.assert_allclose(history[-1], batch, rtol=1e-6)
    exact = RecursiveLeastSquares(3).fit(phi, phi @ theta)
    np.testing.assert_allclose(exact[-1], theta, rtol=1e-6)  # up to the weak prior
    np.testing.assert_allclose(exact[10], theta, rtol=1e-4)  # identified after a few rows


def test_rls_with_forgetting_is_exponentially_weighted_least_squares() -> None:
    rng = np.random.default_rng(4)
    n, lam = 2000, 0.98
    phi = rng.standard_normal((n, 2))
    theta = np.where(np.arange(n)[:, None] < 1000, [1.0, 2.0], [1.5, 2.0])
    y = np.sum(phi * theta, axis=1) + 0.05 * rng.standard_normal(n)
    held = RecursiveLeastSquares(2).fit(phi, y)[-1]
    tracked = RecursiveLeastSquares(2, forgetting=lam).fit(phi, y)[-1]
    w = np.sqrt(lam ** np.arange(n - 1, -1, -1))
    weighted = np.linalg.lstsq(phi * w[:, None], y * w, rcond=None)[0]
    np.testing.assert_allclose(tracked, weighted, rtol=1e-9)
    assert tracked[0] == pytest.approx(1.5, abs=0.05)
    assert abs(held[0] - 1.5) > 0.1


def test_regression_rows_hold_on_exact_samples() -> None:
    """The integrated equations, with the true parameters, fit the noise-free samples."""
    fine = REF.replace(sensor_noise_m=0.0, sensor_resolution_m=1e-15, current_resolution_a=1e-12)
    record = VcmAlone(fine).run(Multisine().voltage_v(np.arange(3000) * 1e-3))
    args = (record.voltage_v, record.position_m, record.coil_current_a, 1e-3)
    phi_e, y_e = electrical_regression(*args)
    phi_m, y_m = mechanical_regression(*args)
    theta_e = [L := 0.094, R := 3.657, 4.029, R / L]
    theta_m = [4.029 / 0.063, 4.029 / (0.063 * L), 1.778 / 0.063]
    assert np.max(np.abs(phi_e @ theta_e - y_e)) < 1e-4 * np.max(np.abs(y_e))
    assert np.max(np.abs(phi_m @ theta_m - y_m)) < 1e-4 * np.max(np.abs(y_m))


def test_force_constant_is_taken_equal_to_the_back_emf_constant() -> None:
    """The scale assumption of the paper: a plant with K_v != K_m shows it as an error in K_v."""
    result = identify(REF.replace(force_constant_n_per_a=4.4))
    assert (
        result["identified"]["force_constant_n_per_a"]
        == (result["identified"]["back_emf_constant_vs_per_m"])
    )
    assert result["identified"]["back_emf_constant_vs_per_m"] == pytest.approx(4.029, rel=0.02)
    assert result["relative_error"]["force_constant_n_per_a"] > 0.05


def test_deterministic_for_a_seed(reference_result: dict[str, Any]) -> None:
    assert identify(seed=0) == reference_result
    other = identify(seed=5)
    assert other["identified"] != reference_result["identified"]
    assert max(other["relative_error"].values()) < 0.02


def test_excitation_that_throws_the_shaft_out_of_range_is_refused() -> None:
    strong = Multisine(frequencies_hz=(1.0, 30.0), amplitudes_v=(2.0, 2.0))
    with pytest.raises(IdentificationError, match="sensor"):
        identify(excitation=strong)


@pytest.mark.parametrize(
    "kwargs",
    [{"duration_s": 1.0}, {"dt_s": -1e-3}, {"cutoff_hz": 600.0}, {"duration_s": float("nan")}],
)
def test_bad_arguments_are_refused(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        identify(**kwargs)


def test_multisine_stays_within_the_drive() -> None:
    wave = Multisine()
    t = np.arange(20_000) * 1e-3
    v = wave.voltage_v(t)
    assert np.max(np.abs(v)) < 9.0
    assert v[0] == 0.0
    with pytest.raises(ValueError):
        Multisine(frequencies_hz=(1.0,), amplitudes_v=(1.0, 2.0))
