"""Drive and sensing electronics: 16-bit DACs, the gap sensor, the current monitor (stage.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from sim import SimStage, StageParams
from sim.electronics import dac_bipolar, dac_unipolar, gap_sensor, quantize, require_finite

VCM_LSB_V = 20.0 / 65536  # 16 bits over +/-10 V, gain 1
PZT_LSB_V = 10.0 / 65536 * 15.0  # 16 bits over 0..10 V, gain 15
HOLD_VOLTS = 2.2 / 4.029 * 3.657  # 2.2 N of VCM thrust at standstill


# --- DACs ----------------------------------------------------------------------------------------


def test_vcm_dac_is_16_bit_twos_complement() -> None:
    assert dac_bipolar(1.0, 10.0, 16) == pytest.approx(3277 * VCM_LSB_V, abs=1e-15)
    assert dac_bipolar(-1.0, 10.0, 16) == pytest.approx(-3277 * VCM_LSB_V, abs=1e-15)
    assert dac_bipolar(VCM_LSB_V * 0.49, 10.0, 16) == 0.0
    assert dac_bipolar(VCM_LSB_V * 0.51, 10.0, 16) == pytest.approx(VCM_LSB_V)
    # two's complement: -32768 .. +32767 codes, so -10 V is reachable and +10 V is not
    assert dac_bipolar(10.0, 10.0, 16) == pytest.approx(10.0 - VCM_LSB_V, abs=1e-15)
    assert dac_bipolar(-10.0, 10.0, 16) == pytest.approx(-10.0, abs=1e-15)


def test_pzt_dac_is_16_bit_straight_binary() -> None:
    lsb = 10.0 / 65536
    assert dac_unipolar(5.0, 10.0, 16) == pytest.approx(32768 * lsb, abs=1e-15)
    assert dac_unipolar(-1.0, 10.0, 16) == 0.0
    assert dac_unipolar(10.0, 10.0, 16) == pytest.approx(65535 * lsb, abs=1e-15)


def test_set_vcm_voltage_returns_the_dac_value() -> None:
    stage = SimStage()
    for volts in (1.0, -3.3, HOLD_VOLTS, 0.0001):
        produced = stage.set_vcm_voltage(volts)
        code = produced / VCM_LSB_V
        assert code == pytest.approx(round(code), abs=1e-9)
        assert abs(produced - volts) <= VCM_LSB_V / 2 + 1e-15
        assert stage.vcm_voltage_v == produced
    assert stage.set_vcm_voltage(1.0) == pytest.approx(1.00006103515625, abs=1e-15)


@pytest.mark.parametrize(
    ("volts", "expected"), [(12.0, 10.0 - VCM_LSB_V), (1e9, 10.0 - VCM_LSB_V), (-12.0, -10.0)]
)
def test_out_of_range_vcm_volts_saturate(volts: float, expected: float) -> None:
    assert SimStage().set_vcm_voltage(volts) == pytest.approx(expected, abs=1e-12)


def test_pzt_amplitude_passes_the_dac_and_gain_15() -> None:
    stage = SimStage()
    produced = stage.fire_pzt_pulse(100.0, 2e-3)
    assert produced == pytest.approx(43691 * PZT_LSB_V, abs=1e-12)  # 100.0015 V
    assert abs(produced - 100.0) <= PZT_LSB_V / 2
    stage.advance(5e-3)
    assert stage.fire_pzt_pulse(200.0, 2e-3) == pytest.approx(65535 * PZT_LSB_V, abs=1e-12)
    stage.advance(5e-3)
    fired = stage.pulses_fired
    assert stage.fire_pzt_pulse(-20.0, 2e-3) == 0.0  # unipolar: no negative drive
    assert stage.pulses_fired == fired
    assert not stage.pulse_active


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "ten", None, [1.0]])
def test_bad_vcm_volts_raise_naming_the_argument(bad: object) -> None:
    stage = SimStage()
    stage.set_vcm_voltage(1.0)
    with pytest.raises(ValueError, match="volts"):
        stage.set_vcm_voltage(bad)  # type: ignore[arg-type]
    assert stage.vcm_voltage_v == pytest.approx(1.0, abs=VCM_LSB_V)  # unchanged


@pytest.mark.parametrize("bad", [math.nan, math.inf, "big"])
def test_bad_pzt_arguments_raise_naming_the_argument(bad: object) -> None:
    stage = SimStage()
    with pytest.raises(ValueError, match="amplitude_v"):
        stage.fire_pzt_pulse(bad, 2e-3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="width_s"):
        stage.fire_pzt_pulse(50.0, bad)  # type: ignore[arg-type]
    assert not stage.pulse_active
    assert stage.pulses_fired == 0


def test_require_finite_names_the_argument() -> None:
    assert require_finite("gain", 3) == 3.0
    with pytest.raises(ValueError, match="gain must be finite"):
        require_finite("gain", math.nan)
    with pytest.raises(ValueError, match="gain must be a number"):
        require_finite("gain", "x")  # type: ignore[arg-type]


# --- Gap sensor ----------------------------------------------------------------------------------


def _held_stage(seed: int = 0, params: StageParams | None = None) -> SimStage:
    """The table resting in presliding under a 2.2 N thrust, about 1.467 um from the origin."""
    stage = SimStage(params, seed=seed)
    stage.set_vcm_voltage(HOLD_VOLTS)
    stage.advance(0.5)
    return stage


def _positions(stage: SimStage, n: int) -> np.ndarray:
    return np.array([stage.read().position_m for _ in range(n)])


def test_readings_are_multiples_of_10_nm() -> None:
    readings = _positions(_held_stage(), 500)
    codes = readings / 10e-9
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)
    assert len(np.unique(np.round(codes))) >= 2  # the 2 nm noise flips the last digit


def test_raw_noise_is_2_nm_rms_before_quantization() -> None:
    fine = StageParams.reference().replace(sensor_resolution_m=1e-13)
    stage = _held_stage(seed=3, params=fine)
    truth = stage.true_position_m
    readings = _positions(stage, 2000)
    assert np.std(readings) == pytest.approx(2e-9, rel=0.05)
    assert abs(np.mean(readings) - truth) < 0.2e-9


def _quantized_moments(truth_m: float) -> tuple[float, float]:
    """Mean and std of round((truth + N(0, 2 nm)) / 10 nm) * 10 nm, exactly."""
    codes = np.arange(round(truth_m / 10e-9) - 5, round(truth_m / 10e-9) + 6)
    upper = norm.cdf((codes * 10e-9 + 5e-9 - truth_m) / 2e-9)
    lower = norm.cdf((codes * 10e-9 - 5e-9 - truth_m) / 2e-9)
    prob = upper - lower
    mean = float(np.sum(prob * codes * 10e-9))
    return mean, float(np.sqrt(np.sum(prob * (codes * 10e-9 - mean) ** 2)))


def test_quantized_readings_match_2_nm_noise_plus_10_nm_steps() -> None:
    stage = _held_stage(seed=11)
    truth = stage.true_position_m
    assert truth == pytest.approx(2.2 / 1.5e6, rel=2e-3)
    readings = _positions(stage, 2000)
    mean, std = _quantized_moments(truth)
    # sampling errors of 2000 reads: ~0.1 nm on the mean, ~0.07 nm on the std
    assert abs(np.mean(readings) - mean) < 0.4e-9
    assert np.std(readings) == pytest.approx(std, abs=0.3e-9)
    assert abs(np.mean(readings) - truth) < 2e-9


def test_reading_on_a_grid_point_averages_to_the_truth() -> None:
    stage = SimStage(seed=5)  # at rest at the origin: X = 0 exactly
    readings = _positions(stage, 2000)
    assert abs(np.mean(readings)) < 1e-9
    # 2 nm noise flips a reading to +/-10 nm with probability 2 (1 - Phi(2.5)) = 1.2 %
    assert np.std(readings) == pytest.approx(_quantized_moments(0.0)[1], rel=0.25)
    assert 0.05e-9 < np.std(readings) < 2e-9


def test_same_seed_same_readings_other_seed_other_readings() -> None:
    a, b, c = (_positions(_held_stage(seed=s), 200) for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(a != c) > 10


def test_zero_noise_reads_deterministically() -> None:
    quiet = StageParams.reference().replace(sensor_noise_m=0.0)
    stage = _held_stage(params=quiet)
    readings = _positions(stage, 50)
    expected = round(stage.true_position_m / 10e-9) * 10e-9
    np.testing.assert_array_equal(readings, np.full(50, readings[0]))
    assert readings[0] == pytest.approx(expected, abs=1e-15)
    other = _positions(_held_stage(seed=99, params=quiet), 50)
    np.testing.assert_array_equal(readings, other)


def _drive_out(volts: float) -> tuple[SimStage, list[tuple[float, float, bool]]]:
    """Drive the table with a big VCM voltage; (true X, reading, out_of_range) every 0.1 ms."""
    stage = SimStage(seed=2)
    stage.set_vcm_voltage(volts)
    samples = []
    for _ in range(600):
        stage.advance(1e-4)
        r = stage.read()
        samples.append((stage.true_position_m, r.position_m, r.out_of_range))
    return stage, samples


def test_sensor_saturates_at_plus_490_um_and_reports_out_of_range() -> None:
    stage, samples = _drive_out(10.0)
    assert stage.true_position_m > 1e-3  # well past the end of the range
    for truth, reading, out in samples:
        if truth < 489.9e-6:
            assert not out
            assert abs(reading - truth) < 20e-9
        elif truth > 490.1e-6:
            assert out
            assert reading == pytest.approx(490e-6, abs=1e-15)
    outs = [out for *_, out in samples]
    assert 0 < sum(outs) < len(outs)
    assert max(r for _, r, _ in samples) == pytest.approx(490e-6, abs=1e-15)


def test_sensor_saturates_at_minus_10_um_and_reports_out_of_range() -> None:
    stage, samples = _drive_out(-10.0)
    assert stage.true_position_m < -1e-4
    for truth, reading, out in samples:
        if truth > -9.9e-6:
            assert not out
            assert abs(reading - truth) < 20e-9
        elif truth < -10.1e-6:
            assert out
            assert reading == pytest.approx(-10e-6, abs=1e-15)
    outs = [out for *_, out in samples]
    assert 0 < sum(outs) < len(outs)
    assert min(r for _, r, _ in samples) == pytest.approx(-10e-6, abs=1e-15)


@pytest.mark.parametrize(
    ("position_m", "reading_m", "out_of_range"),
    [
        (489.5e-6, 489.5e-6, False),
        (490.5e-6, 490e-6, True),
        (-9.5e-6, -9.5e-6, False),
        (-10.5e-6, -10e-6, True),
    ],
)
def test_range_ends_at_rest(position_m: float, reading_m: float, out_of_range: bool) -> None:
    quiet = StageParams.reference().replace(sensor_noise_m=0.0)
    reading = SimStage(quiet, initial_position_m=position_m).read()
    assert reading.position_m == pytest.approx(reading_m, abs=1e-15)
    assert reading.out_of_range is out_of_range


def test_gap_sensor_function_clips_then_quantizes() -> None:
    assert gap_sensor(600e-6, 0.0, -10e-6, 490e-6, 10e-9) == (pytest.approx(490e-6), True)
    assert gap_sensor(-1.0, 0.0, -10e-6, 490e-6, 10e-9) == (pytest.approx(-10e-6), True)
    reading, out = gap_sensor(123.4567e-6, 1e-9, -10e-6, 490e-6, 10e-9)
    assert reading == pytest.approx(123.46e-6, abs=1e-15)
    assert not out


# --- Current monitor -----------------------------------------------------------------------------


def test_current_monitor_is_quantized_to_5_milliamps() -> None:
    stage = SimStage()
    stage.set_vcm_voltage(HOLD_VOLTS)
    currents, truths = [], []
    for _ in range(60):
        stage.advance(1e-3)  # the current rises with L/R = 26 ms: many distinct values
        currents.append(stage.read().coil_current_a)
        truths.append(stage.true_state[5])
    codes = np.array(currents) / 5e-3
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)
    assert np.max(np.abs(np.array(currents) - truths)) <= 2.5e-3 + 1e-12
    assert len(set(currents)) > 20
    stage.advance(0.5)  # steady: I = V / R = 2.2 N / K_v = 0.546 A
    assert stage.read().coil_current_a == pytest.approx(0.545, abs=1e-12)


def test_quantize_rounds_to_the_nearest_step() -> None:
    assert quantize(0.5461, 5e-3) == pytest.approx(0.545)
    assert quantize(0.5476, 5e-3) == pytest.approx(0.550)
    assert quantize(-0.0026, 5e-3) == pytest.approx(-0.005)
