"""The VCM alone on the identification bench (paper Sec. VI.A): the shaft off the table.

With the table and the PZT spring gone, what is left is exactly linear (paper eq. 2-3):

    L dI/dt    = V - R I - K_m xi_dot
    m xi_ddot  = K_v I - c xi_dot

with state (xi, xi_dot, I) and the parameters of the full stage (`sim.StageParams`: shaft mass,
VCM damping, coil inductance and resistance, force and back-EMF constants). The drive voltage is
held between samples, so one sample period is integrated exactly by a zero-order-hold matrix
exponential computed once at construction: no step-size error at all.

The electronics are those of the stage (`sim.electronics`, spec/stage.md): the VCM command goes
through the 16-bit DAC over +/-10 V and the amplifier of gain 1; the coil current is reported by
the amplifier's current monitor with `current_noise_a` of white noise, quantized to
`current_resolution_a` (5 mA); the shaft position is read with `sensor_noise_m` of white noise,
quantized to `sensor_resolution_m` (10 nm).

Assumption (the paper gives no sensor for this bench): the free shaft travels millimetres under
an excitation strong enough to lift the current well above the 5 mA quantization, far beyond the
stage's 500 um gap sensor. The bench is therefore taken to read the shaft with a longer-range
sensor (a linear encoder, say) of the same 10 nm resolution and the same noise, spanning
+/-`sensor_half_range_m` (10 mm by default) around the shaft's starting position; outside it the
reading saturates and reports out-of-range, as the gap sensor does. The VCM's own end stops are
not modelled: the excitation must keep the shaft inside that range.

Also not modelled: the amplifier's 10 A current limit (it would make the system nonlinear).
`current_limit_exceeded` records whether the true current ever reached it, so a caller can
refuse a run that would have been clipped on the real bench.

Pure: no I/O, no clock; time advances one sample per `step`, and the noise comes from a
generator seeded at construction.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from sim.electronics import dac_bipolar, gap_sensor, quantize, require_finite
from sim.params import StageParams

XI, XI_DOT, I_COIL = 0, 1, 2
STATE_SIZE = 3
BENCH_SENSOR_HALF_RANGE_M = 10e-3


class VcmReading(NamedTuple):
    """What the bench reports at one sample instant."""

    time_s: float
    position_m: float
    coil_current_a: float
    out_of_range: bool


class VcmRecord(NamedTuple):
    """A recorded run: sample k is read at t_k = k dt_s, then voltage_v[k] is held to t_{k+1}."""

    time_s: NDArray[np.float64]
    voltage_v: NDArray[np.float64]
    position_m: NDArray[np.float64]
    coil_current_a: NDArray[np.float64]
    out_of_range: NDArray[np.bool_]


def vcm_alone_model(params: StageParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(A, B) of dx/dt = A x + B V for the free VCM, x = (xi, xi_dot, I)."""
    p = params
    m, c = p.shaft_mass_kg, p.vcm_damping_ns_per_m
    ind, res = p.coil_inductance_h, p.coil_resistance_ohm
    a = np.zeros((STATE_SIZE, STATE_SIZE))
    a[XI, XI_DOT] = 1.0
    a[XI_DOT, XI_DOT] = -c / m
    a[XI_DOT, I_COIL] = p.force_constant_n_per_a / m
    a[I_COIL, XI_DOT] = -p.back_emf_constant_vs_per_m / ind
    a[I_COIL, I_COIL] = -res / ind
    b = np.zeros(STATE_SIZE)
    b[I_COIL] = 1.0 / ind
    return a, b


def zoh_propagator(
    params: StageParams, dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(Phi, Gamma) with x(t + dt) = Phi x(t) + Gamma V for V held over the step: exact."""
    a, b = vcm_alone_model(params)
    aug = np.zeros((STATE_SIZE + 1, STATE_SIZE + 1))
    aug[:STATE_SIZE, :STATE_SIZE] = a
    aug[:STATE_SIZE, STATE_SIZE] = b
    e = scipy.linalg.expm(aug * dt_s)
    return e[:STATE_SIZE, :STATE_SIZE].copy(), e[:STATE_SIZE, STATE_SIZE].copy()


class VcmAlone:
    """The free VCM sampled every `dt_s`. `params` defaults to the reference stage; `seed` fixes
    the sensor and current-monitor noise."""

    def __init__(
        self,
        params: StageParams | None = None,
        seed: int = 0,
        *,
        dt_s: float = 1e-3,
        sensor_half_range_m: float = BENCH_SENSOR_HALF_RANGE_M,
    ) -> None:
        dt_s = require_finite("dt_s", dt_s)
        sensor_half_range_m = require_finite("sensor_half_range_m", sensor_half_range_m)
        if dt_s <= 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        if sensor_half_range_m <= 0.0:
            raise ValueError(f"sensor_half_range_m must be > 0, got {sensor_half_range_m!r}")
        self.params = params if params is not None else StageParams.reference()
        self.dt_s = dt_s
        self.sensor_half_range_m = sensor_half_range_m
        self._phi, self._gamma = zoh_propagator(self.params, dt_s)
        self._x = np.zeros(STATE_SIZE)
        self._k = 0
        self._v = 0.0
        self._rng = np.random.default_rng(seed)
        self.current_limit_exceeded = False

    @property
    def time_s(self) -> float:
        return self._k * self.dt_s

    @property
    def true_state(self) -> NDArray[np.float64]:
        """(xi, xi_dot, I), SI: for tests and plots, never for an identifier."""
        return self._x.copy()

    @property
    def vcm_voltage_v(self) -> float:
        """The amplifier's output as commanded (after the DAC)."""
        return self._v

    def set_vcm_voltage(self, volts: float) -> float:
        """Command the amplifier (held until changed). Returns the voltage the DAC produced."""
        volts = require_finite("volts", volts)
        p = self.params
        dac_v = dac_bipolar(volts / p.vcm_amplifier_gain, p.vcm_dac_range_v, p.dac_bits)
        self._v = dac_v * p.vcm_amplifier_gain
        return self._v

    def step(self) -> None:
        """Advance one sample period with the voltage held."""
        self._x = self._phi @ self._x + self._gamma * self._v
        self._k += 1
        if abs(self._x[I_COIL]) >= self.params.vcm_current_limit_a:
            self.current_limit_exceeded = True

    def read(self) -> VcmReading:
        """The shaft position sensor and the current monitor now (position noise drawn first)."""
        p = self.params
        noise = p.sensor_noise_m * float(self._rng.standard_normal()) if p.sensor_noise_m else 0.0
        half = self.sensor_half_range_m
        position, out_of_range = gap_sensor(
            float(self._x[XI]), noise, -half, half, p.sensor_resolution_m
        )
        current = float(self._x[I_COIL])
        if p.current_noise_a > 0.0:
            current += p.current_noise_a * float(self._rng.standard_normal())
        return VcmReading(
            self.time_s, position, quantize(current, p.current_resolution_a), out_of_range
        )

    def run(self, voltages_v: ArrayLike) -> VcmRecord:
        """Play a voltage sequence, one value per sample: read, command, step. The record's
        voltages are the DAC outputs actually applied."""
        commands = np.asarray(voltages_v, dtype=np.float64).ravel()
        n = commands.size
        time_s = np.empty(n)
        applied = np.empty(n)
        position = np.empty(n)
        current = np.empty(n)
        out = np.zeros(n, dtype=np.bool_)
        for k in range(n):
            r = self.read()
            time_s[k], position[k], current[k], out[k] = r
            applied[k] = self.set_vcm_voltage(float(commands[k]))
            self.step()
        return VcmRecord(time_s, applied, position, current, out)
