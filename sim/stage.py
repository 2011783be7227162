"""`SimStage`: the simulated stage as a device, commands in and readings out.

It behaves as the hardware does: VCM and PZT commands pass through 16-bit DACs and amplifiers,
the table position is seen only through the quantized, noisy gap sensor, the coil current through
the amplifier's current monitor. Time moves only when `advance` is called, so a controller runs
against it in simulated time, as fast as the machine allows.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from sim.electronics import dac_bipolar, dac_unipolar, gap_sensor, quantize, require_finite
from sim.errors import PulseBusyError, SimulatorStalled
from sim.integrator import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    W_EVALS,
    W_REJECTS,
    W_STEPS,
    advance_recorded,
    linear_propagators,
    new_work,
    pzt_voltage,
)
from sim.params import P_FC, P_FS, StageParams
from sim.physics import I_COIL, STATE_SIZE, X_TABLE

MAX_PULSE_WIDTH_S = 1.0
NOISE_BLOCK = 4096
# Integrator steps an advance may take: a floor, plus this many per second advanced. The worst
# 1 ms seen on the reference plant (a 150 V impact into a slipping table) takes a few hundred;
# a budget that runs out means the integrator is stuck, which it must never be.
STEP_BUDGET_MIN = 10_000
STEP_BUDGET_PER_S = 5_000_000


class Reading(NamedTuple):
    """What the hardware reports at one instant."""

    time_s: float
    position_m: float
    coil_current_a: float
    out_of_range: bool


class SimStage:
    """The simulated stage. `params` defaults to the reference stage; `seed` fixes sensor noise.

    The stage starts at rest at the reference origin (or at `initial_position_m`), its clock at 0
    (or at `start_time_s`: a simulation taking over from another)."""

    def __init__(
        self,
        params: StageParams | None = None,
        seed: int = 0,
        *,
        initial_position_m: float = 0.0,
        start_time_s: float = 0.0,
        atol: NDArray[np.float64] | None = None,
        rtol: float | None = None,
    ) -> None:
        self.params = params if params is not None else StageParams.reference()
        self._p = self.params.vector
        self._atol = np.array(DEFAULT_ATOL if atol is None else atol, dtype=np.float64)
        self._rtol = DEFAULT_RTOL if rtol is None else float(rtol)
        self._x = np.zeros(STATE_SIZE)
        # At rest at initial_position_m: shaft and table together, PZT spring relaxed.
        self._x[0] = self._x[X_TABLE] = require_finite("initial_position_m", initial_position_m)
        self._t = require_finite("start_time_s", start_time_s)
        self._rng = np.random.default_rng(seed)
        self._noise: list[float] = []
        self._noise_next = NOISE_BLOCK
        self._vcm_v = 0.0
        self._vcm_asked = 0.0
        self._knots_t = np.zeros(4)
        self._knots_v = np.zeros(4)
        self._n_knots = 0
        self._work, self._scratch = new_work()
        self._phi, self._gamma, self._ab = linear_propagators(self.params)
        self._linear_stats = np.zeros(2, dtype=np.int64)
        self._x_before = np.zeros(STATE_SIZE)
        self._work_before = np.zeros_like(self._work)
        self.step_budget_per_s = float(STEP_BUDGET_PER_S)
        self.pulses_fired = 0

    @property
    def time_s(self) -> float:
        return self._t

    def scale_friction(self, factor: float) -> None:
        """Scale the table's dry friction (Coulomb and static) from now on, the rest of the plant
        as it is: a jammed or contaminated guide. `params` keeps the nominal values; 1.0
        restores them."""
        factor = require_finite("factor", factor)
        if factor <= 0.0:
            raise ValueError(f"factor must be > 0, got {factor:g}")
        p = self.params.vector.copy()
        p[P_FC] *= factor
        p[P_FS] *= factor
        p.flags.writeable = False
        self._p = p

    @property
    def true_state(self) -> NDArray[np.float64]:
        """(xi, xi_dot, X, X_dot, z, I), SI: for tests and plots, never for a controller."""
        return self._x.copy()

    @property
    def true_position_m(self) -> float:
        return float(self._x[X_TABLE])

    @property
    def vcm_voltage_v(self) -> float:
        """The VCM amplifier's commanded output after the DAC (before the current limit)."""
        return self._vcm_v

    @property
    def pzt_voltage_v(self) -> float:
        """The PZT amplifier's output now."""
        if not self.pulse_active:
            return 0.0
        return float(pzt_voltage(self._t, self._knots_t, self._knots_v, self._n_knots))

    @property
    def pulse_active(self) -> bool:
        return self._n_knots > 0 and self._t < self._knots_t[self._n_knots - 1]

    @property
    def integrator_stats(self) -> dict[str, int]:
        return {
            "steps": int(self._work[W_STEPS]),
            "rejected": int(self._work[W_REJECTS]),
            "evaluations": int(self._work[W_EVALS]),
            "linear_steps": int(self._linear_stats[0]),
            "linear_refused": int(self._linear_stats[1]),
        }

    def set_vcm_voltage(self, volts: float) -> float:
        """Command the VCM amplifier (held until changed). Returns the voltage the DAC produced."""
        if volts == self._vcm_asked and type(volts) is float:  # held: nothing to convert again
            return self._vcm_v
        volts = require_finite("volts", volts)
        p = self.params
        dac_v = dac_bipolar(volts / p.vcm_amplifier_gain, p.vcm_dac_range_v, p.dac_bits)
        self._vcm_v = dac_v * p.vcm_amplifier_gain
        self._vcm_asked = volts
        return self._vcm_v

    def fire_pzt_pulse(self, amplitude_v: float, width_s: float) -> float:
        """A trapezoidal PZT pulse starting now: rise pzt_edge_s, hold to width_s, fall pzt_edge_s.

        Returns the amplitude the DAC and amplifier produce (0..150 V on the reference stage).
        """
        amplitude_v = require_finite("amplitude_v", amplitude_v)
        width_s = require_finite("width_s", width_s)
        p = self.params
        edge = p.pzt_edge_s
        if not edge <= width_s <= MAX_PULSE_WIDTH_S:
            raise ValueError(
                f"width_s must be between the edge time {edge:g} s and "
                f"{MAX_PULSE_WIDTH_S:g} s, got {width_s:g}"
            )
        if self.pulse_active:
            raise PulseBusyError(f"a PZT pulse is on until t = {self._knots_t[3]:.6f} s")
        gain = p.pzt_amplifier_gain
        volts = dac_unipolar(amplitude_v / gain, p.pzt_dac_range_v, p.dac_bits) * gain
        t0 = self._t
        self._knots_t[:] = (t0, t0 + edge, t0 + width_s, t0 + width_s + edge)
        self._knots_v[:] = (0.0, volts, volts, 0.0)
        self._n_knots = 4 if volts > 0.0 else 0
        if volts > 0.0:
            self.pulses_fired += 1
        return volts

    def cut_pzt_pulse(self) -> None:
        """End a running PZT pulse now: the amplifier slews down from where it is, in the same
        edge time a full-height edge takes, scaled to the height (e-stop, a latched fault)."""
        if not self.pulse_active:
            return
        t = self._t
        v_now = self.pzt_voltage_v
        height = max(float(self._knots_v[1]), 1e-12)
        fall = max(self.params.pzt_edge_s * v_now / height, 1e-9)
        self._knots_t[:] = (t - 2e-9, t - 1e-9, t, t + fall)
        self._knots_v[:] = (v_now, v_now, v_now, 0.0)

    def advance(self, duration_s: float) -> None:
        """Let the physics run for duration_s with the commands as they are.

        Raises SimulatorStalled if the integrator cannot get there within its step budget; the
        stage is then left at the time it reached."""
        if type(duration_s) is not float or not 0.0 <= duration_s < math.inf:
            duration_s = require_finite("duration_s", duration_s)
            if duration_s < 0.0:
                raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        t1 = self._t + duration_s
        reached = advance_recorded(
            self._x,
            self._x_before,
            self._work_before,
            STEP_BUDGET_MIN + self.step_budget_per_s * duration_s,
            self._t,
            t1,
            self._vcm_v,
            self._knots_t,
            self._knots_v,
            self._n_knots,
            self._p,
            self._atol,
            self._rtol,
            self._work,
            self._scratch,
            self._phi,
            self._gamma,
            self._ab,
            self._linear_stats,
        )
        if reached < t1:
            replay = self._replay_state(duration_s)
            self._t = reached
            raise SimulatorStalled(
                f"simulator stalled: the integrator spent its step budget at t = {reached:.9f} s "
                f"of an advance from {replay['time_s']:.9f} s to {t1:.9f} s",
                replay,
            )
        self._t = t1

    def _replay_state(self, duration_s: float) -> dict[str, Any]:
        """The state before the advance now running, as JSON-ready data."""
        return {
            "time_s": self._t,
            "duration_s": duration_s,
            "state": self._x_before.tolist(),
            "vcm_voltage_v": self._vcm_v,
            "knots_t": self._knots_t.tolist(),
            "knots_v": self._knots_v.tolist(),
            "n_knots": self._n_knots,
            "work": self._work_before.tolist(),
            "params": self.params.as_dict(),
            "physics_vector": self._p.tolist(),
            "atol": self._atol.tolist(),
            "rtol": self._rtol,
        }

    @classmethod
    def from_replay(cls, replay: dict[str, Any]) -> SimStage:
        """A stage in the state a SimulatorStalled recorded, ready to repeat that advance."""
        stage = cls(
            StageParams.from_mapping(replay["params"]),
            atol=np.array(replay["atol"]),
            rtol=float(replay["rtol"]),
        )
        stage._x[:] = replay["state"]
        stage._t = float(replay["time_s"])
        stage._vcm_v = float(replay["vcm_voltage_v"])
        stage._vcm_asked = math.nan  # the next command is converted afresh
        stage._knots_t[:] = replay["knots_t"]
        stage._knots_v[:] = replay["knots_v"]
        stage._n_knots = int(replay["n_knots"])
        stage._work[:] = replay["work"]
        p = np.array(replay["physics_vector"], dtype=np.float64)
        p.flags.writeable = False
        stage._p = p
        return stage

    def read(self) -> Reading:
        """The sensor and current monitor now."""
        p = self.params
        x = self._x
        noise = p.sensor_noise_m * self._normal() if p.sensor_noise_m > 0.0 else 0.0
        position, out_of_range = gap_sensor(
            float(x[X_TABLE]), noise, p.sensor_min_m, p.sensor_max_m, p.sensor_resolution_m
        )
        current = float(x[I_COIL])
        if p.current_noise_a > 0.0:
            current += p.current_noise_a * self._normal()
        return Reading(self._t, position, quantize(current, p.current_resolution_a), out_of_range)

    def _normal(self) -> float:
        """One standard normal draw, from a block drawn ahead (a scalar draw costs 20x more)."""
        if self._noise_next >= NOISE_BLOCK:
            self._noise = self._rng.standard_normal(NOISE_BLOCK).tolist()
            self._noise_next = 0
        value = self._noise[self._noise_next]
        self._noise_next += 1
        return value
