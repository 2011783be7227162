"""Impact force control of the PZT for the last micrometres (paper Sec. IV.B; spec/control.md).

The VCM holds a constant thrust toward the target, below kinetic friction: the table rests in a
presliding state, and each PZT impact makes it slip a little in the thrust's direction. Each PZT
period the controller may fire one pulse, sized by a step model step = k (V - V0)^1.5 whose gain k
is identified online, per direction, from each pulse's measured step.

Near the target the table is positioned by trimming the thrust: while the friction stays elastic
the table moves by dF / sigma0, smoothly and with the DAC's resolution (about 0.2 nm). The trim
also takes back an overshoot; an overshoot beyond its reach reverses the thrust and repeats the
approach from the other side.

A slow continuous jog is a train of such impacts under the hold thrust: each PZT period a pulse
sized to catch the table up with a reference running at the jog's velocity (at most one step
behind it). Tracked by the VCM alone, a jog this slow stick-slips in lurches of micrometres
(friction falls with speed below the Stribeck velocity); stepped, it moves in steps of tens of
nanometres and a stop holds within a step of where it landed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from backend.control.forcing import CoilForcing
from backend.control.model import NominalModel

SETTLE, DECIDE, AFTER_PULSE, LOCKED = 0, 1, 2, 3
# A stepping jog fires once its reference is this far ahead (slower jogs fire less often: a
# step under the sensor's few counts cannot be measured to learn the step model from).
JOG_MIN_STEP_M = 40e-9
# Its reference runs at most this far ahead of the table (a table the pulses cannot keep up
# with is not chased by a reference running away from it).
JOG_LEAD_MAX_M = 1e-6


@dataclass(frozen=True, slots=True)
class IfcTuning:
    pzt_period_ticks: int  # VCM ticks (1 ms) between pulse decisions
    pulse_width_s: float
    hold_thrust_fraction: float  # hold thrust over the estimated Coulomb friction
    trim_limit_fraction: float  # largest trimmed thrust over the estimated Coulomb friction
    aim_fraction: float  # wanted step over the remaining error
    aim_beyond_m: float  # plus this much past the target (the trim takes it back)
    threshold_v: float  # V0 of the step model
    step_gain_m: float  # initial k of the step model (m / V^1.5)
    settle_ticks: int  # after a thrust change
    forcing_time_constant_s: float  # coil current rise with voltage forcing (L/R: none)
    trim_gain: float  # fraction of the elastic correction applied per trim
    lock_tolerance_m: float  # averaged error at which the table is in position
    average_ticks: int  # readings averaged for pulse decisions and step measurements
    fine_band_m: float  # within this error, decide on the longer average (trim and lock)
    fine_average_ticks: int


class ImpactForceController:
    """Per 1 ms tick: VCM voltage and, at most once per PZT period, a pulse amplitude."""

    __slots__ = (
        "_avg",
        "_avg_i",
        "_coulomb_n",
        "_dt",
        "_force_n",
        "_forcing",
        "_jog_ref_m",
        "_jog_v",
        "_k",
        "_model",
        "_phase",
        "_pulse_v",
        "_stiffness",
        "_ticks",
        "_trim_df",
        "_trim_y0",
        "_tune",
        "_y_before",
        "direction",
        "force_n",
        "pulse_amplitude_v",
        "pulses",
        "vcm_voltage_v",
    )

    def __init__(self, model: NominalModel, tuning: IfcTuning, dt_s: float) -> None:
        self._model = model
        self._tune = tuning
        self._k = [tuning.step_gain_m, tuning.step_gain_m]  # forward, backward
        self._avg = [0.0] * max(tuning.average_ticks, tuning.fine_average_ticks)
        self._avg_i = 0
        self._coulomb_n = model.coulomb_friction_n
        self._stiffness = model.bristle_stiffness_n_per_m
        self._trim_df = 0.0
        self._trim_y0 = 0.0
        self._dt = dt_s
        self._jog_v = 0.0
        self._jog_ref_m = 0.0
        tau_l = model.coil_time_constant_s
        self._forcing = CoilForcing(tau_l, tuning.forcing_time_constant_s, dt_s)
        self._phase = SETTLE
        self._ticks = 0
        self._y_before = 0.0
        self._pulse_v = 0.0
        self._force_n = 0.0
        self.force_n = 0.0
        self.direction = 1.0
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0
        self.pulses = 0

    @property
    def locked(self) -> bool:
        return self._phase == LOCKED

    @property
    def step_gains_m(self) -> tuple[float, float]:
        """The step model's gain k, forward and backward, as learned from the pulses fired."""
        return self._k[0], self._k[1]

    def set_step_gains(self, forward_m: float, backward_m: float) -> None:
        self._k[0], self._k[1] = forward_m, backward_m

    def set_friction_estimate(self, coulomb_n: float) -> None:
        self._coulomb_n = coulomb_n

    @property
    def jog_reference_m(self) -> float:
        return self._jog_ref_m

    def start(self, target_m: float, position_m: float, current_a: float) -> None:
        """Enter the precision state with the coil carrying current_a (measured). A target
        where the table is (a stop) keeps the thrust's direction: reversing it shifts a table
        in presliding by micrometres."""
        self._jog_v = 0.0
        if target_m != position_m:
            self.direction = 1.0 if target_m >= position_m else -1.0
        self._begin(position_m, current_a)

    def jog(self, velocity_m_s: float, position_m: float, current_a: float) -> None:
        """A stepping jog at velocity_m_s (not 0) until the next start()."""
        self._jog_v = velocity_m_s
        self._jog_ref_m = position_m
        self.direction = 1.0 if velocity_m_s > 0.0 else -1.0
        self._begin(position_m, current_a)

    def _begin(self, position_m: float, current_a: float) -> None:
        # The forcing lead starts from the coil's present current, not from the last command.
        self._forcing.reset(current_a * self._model.resistance_ohm)
        self._trim_df = 0.0
        for i in range(len(self._avg)):
            self._avg[i] = position_m
        self._set_force(self.direction * self._tune.hold_thrust_fraction * self._coulomb_n)

    def _set_force(self, force_n: float) -> None:
        limit = self._tune.trim_limit_fraction * self._coulomb_n
        self._force_n = min(max(force_n, -limit), limit)
        self.force_n = self._force_n
        self._phase = SETTLE
        self._ticks = 0

    def _average(self, n: int = 0) -> float:
        """Mean of the last n readings (default: the pulse-decision window)."""
        n = n or self._tune.average_ticks
        buf, size = self._avg, len(self._avg)
        total = 0.0
        for k in range(1, n + 1):
            total += buf[(self._avg_i - k) % size]
        return total / n

    def update(self, target_m: float, position_m: float, still: bool) -> None:
        """One 1 ms tick; sets vcm_voltage_v and pulse_amplitude_v (0 for no pulse)."""
        tune = self._tune
        target_m = self._model.reading_window_center(target_m)
        self._avg[self._avg_i] = position_m
        self._avg_i = (self._avg_i + 1) % len(self._avg)
        self.pulse_amplitude_v = 0.0
        self._ticks += 1
        if self._jog_v != 0.0:
            self._jog_step(position_m, still)
            self._drive_vcm()
            return
        if self._phase == SETTLE and self._ticks >= tune.settle_ticks and still:
            self._phase = DECIDE
        elif self._phase == AFTER_PULSE and self._ticks >= tune.pzt_period_ticks:
            self._learn(self.direction * (self._average() - self._y_before))
            self._phase = DECIDE
        elif self._phase == LOCKED:
            error = target_m - self._average(tune.fine_average_ticks)
            if abs(error) > 3.0 * tune.lock_tolerance_m:
                self._phase = DECIDE
        if self._phase == DECIDE:
            self._decide(target_m)
        self._drive_vcm()

    def _jog_step(self, position_m: float, still: bool) -> None:
        """One tick of a stepping jog: the reference runs on; once a period after the last
        pulse, a pulse that brings the table to where the reference will be a period on."""
        tune = self._tune
        d = self.direction
        y = self._average()
        ref = self._jog_ref_m + self._jog_v * self._dt
        if d * (ref - y) > JOG_LEAD_MAX_M:
            ref = y + d * JOG_LEAD_MAX_M
        self._jog_ref_m = ref
        if self._phase == SETTLE:
            if self._ticks < tune.settle_ticks or not still:
                return
            self._phase = DECIDE
        elif self._phase == AFTER_PULSE:
            if self._ticks < tune.pzt_period_ticks:
                return
            self._learn(d * (y - self._y_before))
            self._phase = DECIDE
        wanted = d * (ref - y) + abs(self._jog_v) * tune.pzt_period_ticks * self._dt
        if wanted >= JOG_MIN_STEP_M:
            self._fire(wanted, y)

    def _decide(self, target_m: float) -> None:
        tune = self._tune
        y = self._average()
        error = target_m - y
        if abs(error) <= tune.fine_band_m:
            if self._ticks < tune.fine_average_ticks:
                return  # let the longer average fill after the last action
            error = target_m - self._average(tune.fine_average_ticks)
            if abs(error) <= tune.lock_tolerance_m:
                self._phase = LOCKED
                return
        self._learn_stiffness(target_m - error)
        limit = tune.trim_limit_fraction * self._coulomb_n
        trimmed = self._force_n + tune.trim_gain * self._stiffness * error
        hold = self.direction * tune.hold_thrust_fraction * self._coulomb_n
        ahead = error * self.direction > 0.0
        if -limit <= trimmed <= limit and (not ahead or trimmed * self.direction <= limit):
            self._trim_df = trimmed - self._force_n
            self._trim_y0 = target_m - error
            self._set_force(trimmed)
            return
        if not ahead:
            # Past the target by more than the trim can take back: approach from the other side.
            self.direction = -self.direction
            self._set_force(self.direction * tune.hold_thrust_fraction * self._coulomb_n)
            return
        if abs(self._force_n - hold) > 0.05 * abs(hold):
            self._set_force(hold)  # restore the presliding thrust before an impact
            return
        wanted = tune.aim_fraction * abs(error) + tune.aim_beyond_m
        self._fire(wanted, y)

    def _learn_stiffness(self, y_m: float) -> None:
        """The presliding stiffness seen by the last trim: dF over the move it caused."""
        df, self._trim_df = self._trim_df, 0.0
        moved = y_m - self._trim_y0
        if abs(df) < 0.01 or abs(moved) < 5e-9 or moved * df <= 0.0:
            return
        nominal = self._model.bristle_stiffness_n_per_m
        measured = min(max(df / moved, 0.3 * nominal), 3.0 * nominal)
        self._stiffness = (self._stiffness * measured) ** 0.5

    def _fire(self, wanted_m: float, y_m: float) -> None:
        tune = self._tune
        k = self._k[0 if self.direction > 0 else 1]
        volts = tune.threshold_v + (wanted_m / k) ** (2.0 / 3.0)
        volts = min(volts, self._model.pzt_voltage_max_v)
        self._pulse_v = volts
        self.pulse_amplitude_v = volts
        self._y_before = y_m
        self.pulses += 1
        self._phase = AFTER_PULSE
        self._ticks = 0

    def _learn(self, step_m: float) -> None:
        """Update the step model's gain from the measured step of the last pulse."""
        tune = self._tune
        i = 0 if self.direction > 0 else 1
        drive = max(self._pulse_v - tune.threshold_v, 1.0) ** 1.5
        if step_m > 30e-9:
            measured = step_m / drive
            ratio = min(max(measured / self._k[i], 0.25), 4.0)
            self._k[i] *= ratio**0.7
        elif self._pulse_v < self._model.pzt_voltage_max_v:
            self._k[i] *= 0.6  # barely moved: the model overestimates; drive harder next time

    def resync(self, current_a: float) -> None:
        """After ticks whose drive the board played from a plan: the forcing from the current
        measured now, and a thrust change decided meanwhile settles from now on (it was only
        applied now)."""
        self._forcing.reset(current_a * self._model.resistance_ohm)
        if self._phase == SETTLE:
            self._ticks = 0

    def cancel_pulse(self) -> None:
        """The pulse just decided was not fired (its plan reached the board too late): decide
        again, and learn nothing from a step that did not happen."""
        if self._phase == AFTER_PULSE:
            self.pulses -= 1
            self._phase = DECIDE
            self._ticks = 0

    def predict(self, out: Any, count: int) -> None:
        """out[1:count]: the thrust's drive on the coming ticks (the coil forcing played on)."""
        steady = self._model.volts_for_force(self._force_n)
        self._forcing.predict(out, 1, count, steady, self._model.vcm_voltage_limit_v)

    def _drive_vcm(self) -> None:
        """Voltage for the commanded force, with forcing that speeds up the coil current."""
        v_target = self._model.volts_for_force(self._force_n)
        v = self._forcing.update(v_target)
        v_max = self._model.vcm_voltage_limit_v
        self.vcm_voltage_v = min(max(v, -v_max), v_max)
