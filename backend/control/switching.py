"""The switching controller of the paper (Fig. 5-6, eq. 7-8): IVSC on the VCM for long moves,
IFC on the PZT for the last micrometres, forward and backward.

Pure: `tick(position_m, current_a)` once per 1 ms sample with what the hardware gives, and the
commands come back as attributes (no allocation per tick). Modes:
- rough: IVSC while |r - y| >= eps or the table still moves;
- precision: IFC once |r - y| < eps at standstill (paper: eps = 10 um);
- holding: in position; re-entered precision (or rough) when disturbed beyond tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from backend.control.estimator import RigidObserver
from backend.control.ifc import IfcTuning, ImpactForceController
from backend.control.model import NominalModel
from backend.control.rough import RoughMove, RoughTuning
from backend.hardware.stage import TICK_S
from backend.records import Mode

IDLE, ROUGH, PRECISION, HOLDING = Mode.IDLE, Mode.ROUGH, Mode.PRECISION, Mode.HOLDING
HOLD_TOLERANCE_M = 10e-9 * (1 + 1e-6)
# A rough move can overshoot by tens of micrometres, and past a sensor end the controller is
# blind. A target this close to an end, approached from inside, is reached in two parts: a rough
# move to a waypoint END_GUARD_M inside it, then precision steps of at most STAGE_FRACTION * eps,
# each started from standstill (where the IFC overshoots by about a micrometre, not tens).
END_GUARD_M = 25e-6
HALT_DECEL_M_S2 = 10.0  # a quick stop; the VCM can brake at ~40 m/s^2 (10 A x 4 N/A on ~1 kg)
STAGE_FRACTION = 0.875
STAGE_REACHED_M = 0.5e-6  # an intermediate step counts as reached this close, at standstill
# Coulomb friction is learned from the force balance over the last few ticks of sliding, the
# table's acceleration from the second difference of the readings across them (ends and middle,
# exact for any motion), the thrust weighted alike (a triangle). Judged on the observer's
# acceleration, which lags, the slips of a stick-slip read low (the thrust, 1.8 N, while the
# table braked): the estimate sank, the lower it was the more the table stick-slipped, and every
# later long move of the console crawled at 80 um/s (1.0 N learned: 10 -> 470 um not done in
# 5 s). Over 9 ms the 10 nm steps of the sensor make less than 0.01 N of it.
FRICTION_WINDOW_TICKS = 9  # odd
FRICTION_SAMPLES_KEPT = 50.0  # the estimate averages about this many ticks' figures
# Learned from sliding faster than this many Stribeck velocities: a table that stick-slips on
# more friction than the model's slips at 1-3 mm/s, and learned only above 3 mm/s it never
# learned it (median settle 0.51 s with 30 % more friction, 0.17 s learned).
LEARN_SPEED_STRIBECKS = 1.0
# A continuous jog this slow or slower steps on the PZT (ImpactForceController.jog): on the VCM
# alone it stick-slips, in lurches of several micrometres at 10 um/s (a stop in one held 6 um
# from where the table had been when it was asked). Faster ones track a ramp on the VCM.
STEP_JOG_MAX_M_S = 100e-6


@dataclass(frozen=True, slots=True)
class SwitchingTuning:
    name: str
    observer_bandwidth_rad_s: float
    switch_error_m: float  # eps of eq. 8
    standstill_m_per_s: float
    standstill_ticks: int
    rough: RoughTuning
    ifc: IfcTuning


TUNABLE = {  # what commissioning may choose for a stage (see backend.runtime.tune)
    "rough.pole_rad_s",
    "rough.switching_gain_v",
    "rough.boundary_layer",
    "rough.max_speed_m_s",
    "rough.max_accel_m_s2",
    "rough.breakaway_margin",
    "switch_error_m",
    "ifc.hold_thrust_fraction",
}


def with_gains(tuning: SwitchingTuning, gains: tuple[tuple[str, float], ...]) -> SwitchingTuning:
    """The tuning with these parameters put in; an unknown name is a ValueError naming it."""
    rough: dict[str, Any] = {}
    ifc: dict[str, Any] = {}
    top: dict[str, Any] = {}
    for name, value in gains:
        if name not in TUNABLE:
            raise ValueError(f"gain {name!r} is not tunable; one of {', '.join(sorted(TUNABLE))}")
        part, _, field_name = name.rpartition(".")
        {"rough": rough, "ifc": ifc, "": top}[part][field_name] = value
    if ifc.get("hold_thrust_fraction", 0.0) > tuning.ifc.trim_limit_fraction:
        ifc["trim_limit_fraction"] = ifc["hold_thrust_fraction"]
    return replace(
        tuning, rough=replace(tuning.rough, **rough), ifc=replace(tuning.ifc, **ifc), **top
    )


class SwitchingController:
    __slots__ = (
        "_current_a",
        "_dt",
        "_final_m",
        "_friction_n",
        "_friction_w",
        "_furthest_m",
        "_ifc",
        "_jogging",
        "_model",
        "_observer",
        "_rough",
        "_still",
        "_tune",
        "_win_dir",
        "_win_i",
        "_win_n",
        "_win_x",
        "mode",
        "pulse_amplitude_v",
        "pulse_width_s",
        "target_m",
        "vcm_voltage_v",
    )

    def __init__(
        self, tuning: SwitchingTuning, model: NominalModel | None = None, dt_s: float = TICK_S
    ) -> None:
        self._model = model or NominalModel.reference()
        m = self._model
        if m.pzt_step_gain_m is not None and m.pzt_threshold_v is not None:
            # A commissioned stage: the step model starts from what was measured on it.
            ifc = replace(tuning.ifc, step_gain_m=m.pzt_step_gain_m, threshold_v=m.pzt_threshold_v)
            tuning = replace(tuning, ifc=ifc)
        if m.gains:
            tuning = with_gains(tuning, m.gains)
        self._tune = tuning
        self._dt = dt_s
        self._observer = RigidObserver.kinematic(dt_s, tuning.observer_bandwidth_rad_s)
        self._rough = RoughMove(m, tuning.rough, dt_s)
        self._ifc = ImpactForceController(m, tuning.ifc, dt_s)
        self._friction_n = m.coulomb_friction_n
        self._friction_w = 0.0
        self._win_x = [0.0] * FRICTION_WINDOW_TICKS  # a ring of readings (m), currents (A)
        self._win_i = [0.0] * FRICTION_WINDOW_TICKS
        self._win_n = 0
        self._win_dir = 0.0
        self._still = 0
        self._jogging = False
        self._furthest_m = 0.0  # a jog's furthest reading in its direction (see halt_point)
        self._final_m = math.nan  # the operator's target while stepping toward it near an end
        self._current_a = 0.0
        self.mode: Mode = IDLE
        self.target_m = 0.0
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0
        self.pulse_width_s = tuning.ifc.pulse_width_s

    @property
    def name(self) -> str:
        return self._tune.name

    @property
    def tuning(self) -> SwitchingTuning:
        return self._tune

    @property
    def u_eq_v(self) -> float:
        return self._rough.ivsc.u_eq if self.mode == ROUGH and self._rough.tracking else 0.0

    @property
    def delta_u_v(self) -> float:
        return self._rough.ivsc.delta_u if self.mode == ROUGH and self._rough.tracking else 0.0

    @property
    def velocity_m_per_s(self) -> float:
        return self._observer.velocity

    @property
    def friction_estimate_n(self) -> float:
        return self._friction_n

    @property
    def pulses(self) -> int:
        return self._ifc.pulses

    def learned(self) -> dict[str, float]:
        fwd, bwd = self._ifc.step_gains_m
        return {
            "coulomb_friction_n": self._friction_n,
            "friction_weight": self._friction_w,
            "pzt_step_gain_forward_m": fwd,
            "pzt_step_gain_backward_m": bwd,
        }

    def adopt(self, learned: dict[str, float]) -> None:
        if "coulomb_friction_n" in learned:
            self._friction_n = learned["coulomb_friction_n"]
            self._friction_w = learned.get("friction_weight", self._friction_w)
        fwd, bwd = self._ifc.step_gains_m
        self._ifc.set_step_gains(
            learned.get("pzt_step_gain_forward_m", fwd),
            learned.get("pzt_step_gain_backward_m", bwd),
        )

    def reset(self, position_m: float) -> None:
        self._observer.reset(position_m)
        self.mode = IDLE
        self.target_m = position_m
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0

    @property
    def reference_m(self) -> float:
        """Where the rough move's reference is now (the target in the other modes)."""
        return self._rough.reference_m if self.mode == ROUGH else self.target_m

    @property
    def stalled(self) -> bool:
        """A rough move's breakaway thrust has reached twice the expected static friction and
        the table has not moved: it is stuck."""
        return self.mode == ROUGH and self._rough.stalled

    @property
    def breakaway_force_n(self) -> float:
        return self._rough.breakaway_force_n if self.mode == ROUGH else 0.0

    @property
    def standstill(self) -> bool:
        return self._still >= self._tune.standstill_ticks

    def jog(self, velocity_m_s: float, position_m: float, current_a: float) -> None:
        """Move at a velocity until the next set_target (which also ends the jog): stepping on
        the PZT up to STEP_JOG_MAX_M_S, on the VCM beyond."""
        self._jogging = True
        self._furthest_m = position_m
        self._final_m = math.nan
        if abs(velocity_m_s) <= STEP_JOG_MAX_M_S:
            self._ifc.set_friction_estimate(self._friction_n)
            self._ifc.jog(velocity_m_s, position_m, current_a)
            self.target_m = position_m
            self.mode = PRECISION
            return
        m = self._model
        static = m.static_friction_n * self._friction_n / m.coulomb_friction_n
        self._rough.start(
            position_m,
            position_m,
            self._observer.velocity,
            current_a,
            static,
            jog_velocity_m_s=velocity_m_s,
        )
        self.mode = ROUGH

    def stop_point(self, max_decel_m_s2: float = 0.5) -> float:
        """Where the table can come to rest from its present velocity at max_decel_m_s2 (the
        default is a cautious figure, for predicting whether a jog stays inside the limits)."""
        v = self._observer.velocity
        return self._observer.position + v * abs(v) / (2.0 * max_decel_m_s2)

    def halt_point(self, position_m: float) -> float:
        """Where a quick stop holds, from the latest reading: the table braked at HALT_DECEL_M_S2
        from its present velocity (the VCM with dry friction can give several times that).
        Never behind the table in the way it was going: neither a velocity estimate that
        flickers the other way in a stick-slip nor the observer's lag in a slip may pull it
        back."""
        if self.mode != ROUGH:
            if self._jogging:  # stepping: a step's reading can run ahead of where it rests
                d = self._ifc.direction
                return self._furthest_m if d * (self._furthest_m - position_m) > 0.0 else position_m
            return position_m
        d = self._rough.direction
        v = max(d * self._observer.velocity, 0.0)
        point = position_m + d * v * v / (2.0 * HALT_DECEL_M_S2)
        # A slow jog stick-slips: the table lurches past its reference and is pulled back by a
        # micrometre. Its stop holds where it had got to, not behind (seen: 1 um back).
        if self._jogging and d * (self._furthest_m - point) > 0.0:
            point = self._furthest_m
        return point

    def set_target(
        self, target_m: float, position_m: float, current_a: float, halt: bool = False
    ) -> None:
        """A new target: rough if far or moving, else straight to precision. Near a sensor end,
        approached from inside, through a waypoint and precision steps (see END_GUARD_M). A
        halt (a stop to its halt_point) brakes and never breaks away (see RoughMove.start);
        a stepping jog's stop holds in precision where the table is."""
        stepping = self._jogging and self.mode == PRECISION
        self._jogging = False
        self._final_m = math.nan
        m = self._model
        inward = 0.0
        if target_m > m.sensor_max_m - END_GUARD_M and target_m > position_m:
            inward = -1.0
        elif target_m < m.sensor_min_m + END_GUARD_M and target_m < position_m:
            inward = 1.0
        if inward != 0.0 and abs(target_m - position_m) > self._stage_step_m():
            self._final_m = target_m
            waypoint = target_m + inward * END_GUARD_M
            if (waypoint - position_m) * (target_m - position_m) > 0.0:
                target_m = waypoint  # still far: a rough move to the waypoint first
            else:
                target_m = self._next_stage(position_m)
        self.target_m = target_m
        if abs(target_m - position_m) < self._tune.switch_error_m and (
            self._still >= self._tune.standstill_ticks or stepping
        ):
            self._enter_precision(position_m, current_a)
        else:
            self._enter_rough(position_m, current_a, halt)

    def _stage_step_m(self) -> float:
        return STAGE_FRACTION * self._tune.switch_error_m

    def _next_stage(self, from_m: float) -> float:
        """The next intermediate target toward the final one, at most one stage step on."""
        final = self._final_m
        step = self._stage_step_m()
        if abs(final - from_m) <= step:
            self._final_m = math.nan
            return final
        return from_m + (step if final > from_m else -step)

    def _enter_rough(self, position_m: float, current_a: float, halt: bool = False) -> None:
        m = self._model
        static = m.static_friction_n * self._friction_n / m.coulomb_friction_n
        v = self._observer.velocity
        self._rough.start(self.target_m, position_m, v, current_a, static, halt=halt)
        self.mode = ROUGH

    def _enter_precision(self, position_m: float, current_a: float) -> None:
        self._ifc.set_friction_estimate(self._friction_n)
        self._ifc.start(self.target_m, position_m, current_a)
        self.mode = PRECISION

    def tick(self, position_m: float, current_a: float) -> None:
        """One 1 ms sample: update the estimate, then the commands of the active law."""
        self._current_a = current_a
        obs = self._observer
        obs.update(position_m, current_a)
        tune = self._tune
        v = obs.velocity
        self._still = self._still + 1 if abs(v) < tune.standstill_m_per_s else 0
        self.pulse_amplitude_v = 0.0
        if self.mode != ROUGH:
            self._win_n = 0
        if self.mode == ROUGH:
            self._learn_friction(position_m, v, current_a)
            if self._jogging:
                d = self._rough.direction
                if d * (position_m - self._furthest_m) > 0.0:
                    self._furthest_m = position_m
                self.target_m = self._rough.reference_m
                self.vcm_voltage_v = self._rough.update(
                    obs.position, v, self._acceleration(v, current_a), current_a
                )
                return
            error = self.target_m - position_m
            # Within eps: switch at standstill (eq. 8), or as soon as the quintic reference has
            # ended, since near the target the friction feedforward can make the table hunt;
            # the IFC's hold thrust stops it and no pulse fires before it stands still.
            still = self._still >= tune.standstill_ticks
            if (
                self._rough.tracking
                and abs(error) < tune.switch_error_m
                and (
                    still
                    or (self._rough.reference_done and abs(v) < 20.0 * tune.standstill_m_per_s)
                )
            ):
                self._enter_precision(position_m, current_a)
            else:
                self.vcm_voltage_v = self._rough.update(
                    obs.position, v, self._acceleration(v, current_a), current_a
                )
                return
        if self.mode in (PRECISION, HOLDING):
            ifc = self._ifc
            ifc.update(self.target_m, position_m, self._still >= tune.standstill_ticks)
            self.vcm_voltage_v = ifc.vcm_voltage_v
            self.pulse_amplitude_v = ifc.pulse_amplitude_v
            if self._jogging:  # stepping
                if ifc.direction * (position_m - self._furthest_m) > 0.0:
                    self._furthest_m = position_m
                self.target_m = ifc.jog_reference_m
                return
            # Once in position, fine trims within the tolerance keep it holding: precision is
            # re-entered only when the table is disturbed beyond it.
            within = abs(self.target_m - position_m) <= HOLD_TOLERANCE_M
            self.mode = HOLDING if ifc.locked or (self.mode == HOLDING and within) else PRECISION
            if not math.isnan(self._final_m):
                self.mode = PRECISION  # an intermediate step: not in position yet
                if (
                    abs(self.target_m - position_m) < STAGE_REACHED_M
                    and self._still >= tune.standstill_ticks
                ):
                    self.target_m = self._next_stage(self.target_m)
                    self._enter_precision(position_m, current_a)
            if abs(self.target_m - position_m) >= 2.0 * tune.switch_error_m:
                self._enter_rough(position_m, current_a)  # disturbed far away: start over

    def predict(self, out: Any, count: int) -> None:
        """out[0] = this tick's drive, out[1:count] the drives expected on the ticks after it if
        their readings do not come in time (a board plays them out): the rough move's
        feedforward along its reference, the precision thrust's coil forcing, else the drive
        held."""
        out[0] = self.vcm_voltage_v
        if count <= 1:
            return
        if self.mode == ROUGH:
            self._rough.predict(out, count, self._current_a, self._observer.velocity)
        elif self.mode in (PRECISION, HOLDING):
            self._ifc.predict(out, count)
        else:
            for k in range(1, count):
                out[k] = self.vcm_voltage_v

    def replan(self, position_m: float, current_a: float) -> None:
        """The rough move's reference ran on while nobody steered (the console was late and the
        board played the plan): plan it again from where the table is and how it moves."""
        if self.mode != ROUGH:
            return
        if self._jogging:
            self.jog(self._rough.jog_velocity_m_s, position_m, current_a)
            return
        final = self._final_m
        self.set_target(final if not math.isnan(final) else self.target_m, position_m, current_a)

    def resync(self, current_a: float) -> None:
        """The last ticks' drive came from a plan the board played (the console was late), not
        from this tick's law: align the law's coil models with the current measured now."""
        if self.mode == ROUGH:
            self._rough.resync(current_a)
        elif self.mode in (PRECISION, HOLDING):
            self._ifc.resync(current_a)

    def cancel_pulse(self) -> None:
        """The pulse of this tick was not fired: the precision law decides again."""
        self.pulse_amplitude_v = 0.0
        self._ifc.cancel_pulse()

    def _acceleration(self, v: float, current_a: float) -> float:
        """Table acceleration from the measured current and the friction model: the observer's
        disturbance lags a breakaway by tens of milliseconds, the model does not."""
        m = self._model
        if abs(v) < 0.2 * m.stribeck_velocity_m_per_s:
            return 0.0
        friction = (
            (1.0 if v > 0.0 else -1.0)
            * self._friction_n
            * m.stribeck(abs(v))
            / m.coulomb_friction_n
        )
        return (
            m.force_constant_n_per_a * current_a - m.damping_ns_per_m * v - friction
        ) / m.total_mass_kg

    def _learn_friction(self, position_m: float, v: float, current_a: float) -> None:
        """Coulomb friction from the force balance over the last FRICTION_WINDOW_TICKS of
        sliding past the Stribeck region: F_t = K_v I - c v - M a, with the measured current
        and the readings."""
        m = self._model
        direction = 1.0 if v > 0.0 else -1.0
        # Sliding one way, the thrust along the motion, on every sample of the window.
        if not (
            abs(v) >= LEARN_SPEED_STRIBECKS * m.stribeck_velocity_m_per_s
            and current_a * v > 0.0
            and math.isfinite(position_m)
            and (self._win_n == 0 or direction == self._win_dir)
        ):
            self._win_n = 0
            return
        size = FRICTION_WINDOW_TICKS
        n = self._win_n
        x, cur = self._win_x, self._win_i
        x[n % size] = position_m
        cur[n % size] = current_a
        self._win_dir = direction
        n += 1
        self._win_n = n if n < 2 * size else n - size  # a ring: the newest at (n - 1) % size
        if n < size:
            return
        h = size // 2
        first = n % size  # the oldest sample
        span_s = h * self._dt
        # x(+h) - 2 x(0) + x(-h) = integral of (h - |s|) a: the acceleration under a triangle.
        x0, xm, x1 = x[first], x[(first + h) % size], x[(first + 2 * h) % size]
        acc = (x1 - 2.0 * xm + x0) / (span_s * span_s)
        weighted = 0.0
        for k in range(1, 2 * h):
            weighted += (h - abs(k - h)) * cur[(first + k) % size]
        current = weighted / (h * h)
        speed = (x1 - x0) / (2.0 * span_s)
        thrust = m.force_constant_n_per_a * current - m.damping_ns_per_m * speed
        # What the model's Stribeck curve adds at this speed is taken out (a few %): the figure
        # is the Coulomb friction.
        sliding = (thrust - m.total_mass_kg * acc) * direction
        sliding *= m.coulomb_friction_n / m.stribeck(abs(speed))
        if 0.2 * m.coulomb_friction_n < sliding < 3.0 * m.coulomb_friction_n:
            self._friction_w = min(self._friction_w + 1.0, FRICTION_SAMPLES_KEPT)
            self._friction_n += (sliding - self._friction_n) / self._friction_w
