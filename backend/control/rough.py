"""The rough move on the VCM: breakaway, then IVSC tracking of a smooth reference.

A table resting on dry friction does not follow a reference until the thrust exceeds static
friction; a reference that starts without it runs ahead, and the table then lurches after it at
breakaway with a velocity error no linear loop can brake in time. So a move starts with a forced
breakaway: the thrust is driven (with coil forcing) just above the estimated static friction, and
raised while the table stays stuck. Once it slides, the reference is planned from where the table
actually is and how fast it moves, and the IVSC tracks it: a quintic to the target, the paper's
triple-pole response, or a constant-velocity ramp for a continuous jog.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from backend.control.forcing import CoilForcing
from backend.control.ivsc import Ivsc
from backend.control.model import NominalModel
from backend.control.profile import Profile, QuinticProfile, RampProfile, TriplePoleProfile

BREAKAWAY, TRACKING = 0, 1
HOLD_TICKS = 3  # predictions that keep this tick's drive: the plan's normal transport delay
# Predictions this far ahead follow the reference; beyond, the thrust goes to zero and the table
# coasts to rest on friction. A table driven blind along its reference for tens of ms runs on
# wherever the model is wrong (one ran out of the sensor's range on a busy VM); one coasting
# cannot run away, and the console plans the move again from where it is when it is back.
BLIND_TRACK_TICKS = 15
# Blind, the plan also predicts how the table moves under it (coil, mass, damping, Coulomb and
# static friction). Where that speed runs ahead of the reference's by more than this, the plan
# stops feeding friction forward, so friction brakes the table back to the reference's speed: a
# stuck table that the held drive broke away (the law at its voltage limit against the stick)
# otherwise slid on at the speed it lurched to, with the friction fed forward keeping it there:
# 60 um past the target in 12 ms, out of the sensor's range on a move to 23.45 um.
BLIND_OVERSPEED_M_S = 0.5e-3
REST_CURRENT_A = 1e-4  # blind, a table at rest with less current than this: the plan ends in zeros
# A table that has not broken away at this multiple of the static friction it was expected to
# have is stuck (a jammed guide, a crash into something): the supervisor faults on it. Expected
# means the larger of the model's and the learned value: the learned one can dip after a stop
# in mid-slip, and a stall judged on it faulted a table that was breaking away normally (the
# "table stuck" faults seen on busy machines, where stops land at other phases of a move).
STALL_FACTOR = 2.0
# The reference must stay within reach. A table that sticks again mid-move (stick-slip at the
# start of tracking) while its reference runs on breaks away again from where it stopped; a
# moving table this far from its reference gets a new one from where it is and how it moves.
# Else it lurches after a reference far ahead and the tracking law, catching up, arrives too
# fast to brake: a move of 80 -> 450 um right after a short one ran past 490 um (the sensor's
# end) at 11 mm/s for 7 of 60 noise seeds.
RESTICK_LAG_M = 20e-6
STUCK_SPEED_M_S = 0.1e-3
REPLAN_LAG_M = 20e-6


@dataclass(frozen=True, slots=True)
class RoughTuning:
    pole_rad_s: float  # lambda of the IVSC's error dynamics
    switching_gain_v: float
    boundary_layer: float
    profile: str  # "triple-pole" (the paper's closed loop as the reference) or "quintic"
    profile_pole_rad_s: float
    max_speed_m_s: float
    max_accel_m_s2: float
    breakaway_margin: float  # thrust over the estimated static friction at the start
    breakaway_ramp_n_per_s: float  # added while the table stays stuck
    breakaway_distance_m: float  # travel that proves the table slides (beyond presliding)
    breakaway_speed_m_s: float
    forcing_time_constant_s: float


class RoughMove:
    __slots__ = (
        "_dir",
        "_dt",
        "_force_n",
        "_forcing",
        "_ivsc",
        "_jog_v",
        "_model",
        "_phase",
        "_profile",
        "_quintic",
        "_ramp",
        "_start_m",
        "_static_n",
        "_t",
        "_target_m",
        "_triple",
        "_tune",
    )

    def __init__(self, model: NominalModel, tuning: RoughTuning, dt_s: float) -> None:
        self._model = model
        self._tune = tuning
        self._dt = dt_s
        self._ivsc = Ivsc(
            model,
            tuning.pole_rad_s,
            tuning.switching_gain_v,
            tuning.boundary_layer,
            dt_s,
            tuning.forcing_time_constant_s,
        )
        self._forcing = CoilForcing(
            model.coil_time_constant_s, tuning.forcing_time_constant_s, dt_s
        )
        self._quintic = QuinticProfile()
        self._triple = TriplePoleProfile(tuning.profile_pole_rad_s)
        self._ramp = RampProfile()
        self._profile: Profile = self._quintic
        self._jog_v = 0.0
        self._phase = BREAKAWAY
        self._dir = 1.0
        self._force_n = 0.0
        self._static_n = 0.0
        self._start_m = 0.0
        self._target_m = 0.0
        self._t = 0.0

    @property
    def ivsc(self) -> Ivsc:
        return self._ivsc

    @property
    def tracking(self) -> bool:
        return self._phase == TRACKING

    @property
    def reference_done(self) -> bool:
        """The quintic reference has reached the target (never for a triple pole or a jog)."""
        return (
            self._phase == TRACKING
            and self._profile is self._quintic
            and self._t >= self._quintic.duration_s
        )

    @property
    def reference_m(self) -> float:
        return self._profile.r if self._phase == TRACKING else self._start_m

    @property
    def jog_velocity_m_s(self) -> float:
        return self._jog_v

    @property
    def direction(self) -> float:
        """+1 or -1: the way this move (or jog) goes."""
        return self._dir

    @property
    def breakaway_force_n(self) -> float:
        """The thrust the breakaway ramp has reached (0 once tracking)."""
        return self._force_n if self._phase == BREAKAWAY else 0.0

    @property
    def stalled(self) -> bool:
        """Still stuck at STALL_FACTOR times the expected static friction."""
        expected = max(self._static_n, self._model.static_friction_n)
        return self._phase == BREAKAWAY and self._force_n > STALL_FACTOR * expected

    def start(
        self,
        target_m: float,
        position_m: float,
        velocity_m_s: float,
        current_a: float,
        static_friction_n: float,
        jog_velocity_m_s: float = 0.0,
        halt: bool = False,
    ) -> None:
        """A move to target_m, or with jog_velocity_m_s != 0 a jog at that velocity. A halt
        (a stop, to where the table can come to rest) tracks at once, never breaking away: a
        stop that lands as a slip begins, the velocity still under the breakaway speed, had the
        breakaway thrust push the table on toward a target it was already at (7 um past it)."""
        self._jog_v = jog_velocity_m_s
        if jog_velocity_m_s != 0.0:
            target_m = position_m + (1.0 if jog_velocity_m_s > 0.0 else -1.0)
        self._target_m = target_m
        self._start_m = position_m
        self._dir = 1.0 if target_m >= position_m else -1.0
        self._forcing.reset(current_a * self._model.resistance_ohm)
        self._static_n = static_friction_n
        if halt or self._dir * velocity_m_s > self._tune.breakaway_speed_m_s:
            self._track(position_m, velocity_m_s, current_a, halt)
        else:
            self._phase = BREAKAWAY
            self._force_n = self._tune.breakaway_margin * static_friction_n

    def _track(
        self, position_m: float, velocity_m_s: float, current_a: float, halt: bool = False
    ) -> None:
        tune = self._tune
        if self._jog_v != 0.0:
            v0 = velocity_m_s if velocity_m_s * self._jog_v > 0.0 else 0.0
            self._ramp.plan(position_m, v0, self._jog_v, max(tune.max_accel_m_s2, 0.2))
            self._profile = self._ramp
        elif tune.profile == "triple-pole":
            self._triple.plan(position_m, self._target_m)
            self._profile = self._triple
        else:
            d = self._target_m - position_m
            duration = QuinticProfile.duration(d, tune.max_speed_m_s, tune.max_accel_m_s2, 0.02)
            # A table already sliding toward the target keeps its speed into the plan.
            v0 = velocity_m_s if velocity_m_s * d > 0.0 else 0.0
            self._quintic.plan(position_m, v0, self._target_m, duration)
            self._profile = self._quintic
        self._t = 0.0
        self._ivsc.start(0.0, 0.0, 0.0, self._dir, current_a, halt)
        self._phase = TRACKING

    def resync(self, current_a: float) -> None:
        """After ticks whose drive the board played from a plan, not from this law: the coil
        forcing starts again from the current measured now. Breaking away, the thrust ramp
        counts only what the table was given: the plan played blind pushed nothing, and a
        ramp that ran on through the gap called a table that never felt it stuck."""
        m = self._model
        steady = current_a * m.resistance_ohm
        self._forcing.reset(steady)
        self._ivsc.resync(current_a)
        if self._phase == BREAKAWAY:
            applied = self._dir * current_a * m.force_constant_n_per_a
            start = self._tune.breakaway_margin * self._static_n
            self._force_n = max(start, min(self._force_n, applied))

    def predict(self, out: Any, count: int, current_a: float, velocity_m_s: float) -> None:
        """out[1:count]: the drive of the coming ticks had their readings not come (a board
        on its own clock plays them while the console is late). The first HOLD_TICKS keep this
        tick's drive (a plan reaches the board a tick or so after its reading, normally); then
        a servo on the coil model takes the current to the one the reference needs (its mass
        times acceleration plus damping and the friction learned, while the table's predicted
        speed does not run ahead of the reference's), and from BLIND_TRACK_TICKS on, or while
        breaking away, to zero. Open loop in position but bounded in force: a feedback
        correction replayed blind for tens of ms would throw the table (it did, by hundreds of
        um)."""
        m = self._model
        limit = m.vcm_voltage_limit_v
        u0 = float(out[0])
        dt = self._dt
        hold = min(HOLD_TICKS, count)
        for k in range(1, hold):
            out[k] = u0
        if hold >= count:
            return
        r, l_h, kv, km = (
            m.resistance_ohm,
            m.inductance_h,
            m.force_constant_n_per_a,
            m.back_emf_vs_per_m,
        )
        tau = max(self._tune.forcing_time_constant_s, dt)
        mass, damping = m.total_mass_kg, m.damping_ns_per_m
        # The table's own speed, predicted (`speed`), from the measured one on: the coil's
        # back-EMF and the friction it meets follow it, not the reference's.
        friction_scale = self._static_n / m.static_friction_n
        kinetic = friction_scale * m.coulomb_friction_n
        current, speed = current_a, velocity_m_s
        for _ in range(hold):  # the coil under the held drive
            current += (u0 - r * current - km * speed) * dt / l_h
            speed = self._table_step(speed, kv * current - damping * speed, kinetic, dt)
        tracking = self._phase == TRACKING
        prof = self._profile
        used_t = self._t - dt  # the sample the last update drove on
        # The friction fed forward blind is the one learned on this table, not the model's:
        # 30 % less friction than the model, fed the model's, gains 16 mm/s in 20 ms.
        for k in range(hold, count):
            force = 0.0
            if k >= BLIND_TRACK_TICKS or not tracking:
                if speed == 0.0 and abs(current) < REST_CURRENT_A:  # at rest, no current:
                    out[k:count] = 0.0  # the rest of a long horizon is zero drive
                    break
            else:
                prof.sample(used_t + k * dt)
                force = mass * prof.a + damping * prof.v
                ahead = (speed - prof.v) * (1.0 if prof.v >= 0.0 else -1.0)
                sliding = abs(prof.v) > 0.2 * m.stribeck_velocity_m_per_s
                braking = prof.a * prof.v < 0.0
                if sliding and not braking and ahead < BLIND_OVERSPEED_M_S:
                    friction = friction_scale * m.stribeck(abs(prof.v))
                    force += friction if prof.v > 0.0 else -friction
            # Breaking away (or beyond BLIND_TRACK_TICKS), nothing is pushed blind: a table
            # that breaks away meanwhile must stop by itself. At the breakaway thrust it ran
            # 250 um in a 30 ms stall; at 0.8 of the kinetic friction expected, on a table with
            # 30 % less friction than the model, 330 um in a 45 ms one.
            wanted = force / kv
            v = r * wanted + km * speed + l_h * (wanted - current) / tau
            v = min(max(v, -limit), limit)
            out[k] = v
            current += (v - r * current - km * speed) * dt / l_h
            speed = self._table_step(speed, kv * current - damping * speed, kinetic, dt)
        if tracking:
            prof.sample(used_t)

    def _table_step(self, speed: float, push_n: float, kinetic_n: float, dt: float) -> float:
        """The table's speed a tick on under a thrust (less damping), on Coulomb friction: at
        rest it stays unless the thrust beats the static friction learned; sliding, friction
        does not carry it through zero."""
        if speed == 0.0:
            if abs(push_n) <= self._static_n:
                return 0.0
            return (push_n - math.copysign(kinetic_n, push_n)) / self._model.total_mass_kg * dt
        mass = self._model.total_mass_kg
        slowed = speed + (push_n - math.copysign(kinetic_n, speed)) / mass * dt
        return slowed if slowed * speed > 0.0 else 0.0

    def update(
        self, position_m: float, velocity_m_s: float, acceleration_m_s2: float, current_a: float
    ) -> float:
        """One sample: the VCM voltage."""
        tune = self._tune
        if self._phase == BREAKAWAY:
            moved = self._dir * (position_m - self._start_m)
            if (
                moved > tune.breakaway_distance_m
                or self._dir * velocity_m_s > tune.breakaway_speed_m_s
            ):
                self._track(position_m, velocity_m_s, current_a)
            else:
                self._force_n += tune.breakaway_ramp_n_per_s * self._dt
                steady = self._model.volts_for_force(self._dir * self._force_n)
                v = self._forcing.update(steady)
                limit = self._model.vcm_voltage_limit_v
                return min(max(v, -limit), limit)
        prof = self._profile
        prof.sample(self._t)
        lag = self._dir * (prof.r - position_m)
        replannable = prof is not self._triple  # the paper's reference is the paper's law
        if replannable and lag > RESTICK_LAG_M and abs(velocity_m_s) < STUCK_SPEED_M_S:
            self._break_away_again(position_m, current_a)
            return self.update(position_m, velocity_m_s, acceleration_m_s2, current_a)
        if replannable and abs(lag) > REPLAN_LAG_M:
            self._track(position_m, velocity_m_s, current_a, self._ivsc.halting)
            prof = self._profile
            prof.sample(self._t)
        self._t += self._dt
        return self._ivsc.update(
            prof.r, prof.v, prof.a, prof.j, position_m, velocity_m_s, acceleration_m_s2
        )

    def _break_away_again(self, position_m: float, current_a: float) -> None:
        self._phase = BREAKAWAY
        self._start_m = position_m
        self._force_n = self._tune.breakaway_margin * self._static_n
        self._forcing.reset(current_a * self._model.resistance_ohm)
