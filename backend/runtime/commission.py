"""Commissioning on a stage: breakaway shots take the table to the middle of its soft range,
then the experiments of `backend.control.commissioning` drive it tick by tick, every tick
checked against the soft limits, the stage's faults and a stop request; the drives go to zero
after each experiment and on any stop. Last, validation moves with the axis's servo compare the
measured model with the nominal one.

The sequence runs on a `Bench`: in lockstep over a simulated stage in simulated time
(`backend.scenario.commission`: `piezo-console commission --plant` and `bench commission`), or on
a live axis, whose control loop runs each experiment tick by tick on its own clock while the
sequence and the fits run in the console's process (`backend.runtime.live_commission`).
"""

from __future__ import annotations

import dataclasses
import datetime
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from backend.control import commissioning as cm
from backend.control import fits
from backend.control.model import NominalModel
from backend.control.stage_profile import StageProfile, model_from_profile
from backend.control.tunings import SWITCHING_TUNINGS
from backend.hardware.stage import Stage
from backend.runtime import commands as cmd
from backend.runtime import tune
from backend.runtime.lockstep import CommissioningStopped, LockstepBench

VALIDATION_WINDOW_S = 1.0  # a validation move not settled within it counts as not settled
# A new model must beat the one before by this much on the validation's 12 moves: their median
# varies by 6 ms (one standard deviation, the nominal model on the reference plant) from one set
# of targets to another, and a model 4.5 ms "better" on 12 moves was 4 ms worse on 50.
VALIDATION_MARGIN_S = 0.005


class Bench(Protocol):
    """Where the experiments run: `LockstepBench` over a stage in simulated time, or a live
    axis's control loop (`backend.runtime.live_commission`). Either checks every tick against
    the soft limits, the faults and a stop, zeroes the drives after each experiment, and
    raises CommissioningStopped when it had to stop."""

    @property
    def position_m(self) -> float: ...

    @property
    def stage_time_s(self) -> float: ...

    @property
    def tick_s(self) -> float: ...

    def run(self, name: str, kind: str, args: tuple[float, ...] = ()) -> dict[str, Any]: ...

    def note(self, step: str) -> None:
        """The sequence is at this step (one that drives nothing, as tuning)."""
        ...

    def moves(self, model: NominalModel, targets_m: list[float], window_s: float) -> list[float]:
        """Moves with the axis's servo on `model`: each one's time to "settled" (twice the
        window for one that did not settle within it)."""
        ...


class Commissioning:
    """The sequence on one stage's bench: centring, the experiments and their fits, then the
    validation moves."""

    def __init__(
        self,
        bench: Bench,
        config: cmd.ServoConfig,
        model: NominalModel | None = None,
        progress: Callable[[str, dict[str, cm.Measured]], None] | None = None,
        vcm: dict[str, cm.Measured] | None = None,
    ) -> None:
        """`vcm`: the VCM's own identification (force and back-EMF constants, shaft mass,
        damping), made on its bench (the paper's experiment); without it the nominal model's
        force constant is taken."""
        self.vcm = vcm or {}
        self.bench = bench
        self.config = config
        self.model = model or NominalModel.reference()
        self.progress = progress
        kv = self.vcm.get("force_constant_n_per_a")
        self._kv = kv.value if kv is not None else self.model.force_constant_n_per_a

    @classmethod
    def lockstep(
        cls,
        stage: Stage,
        config: cmd.ServoConfig,
        model: NominalModel | None = None,
        stop: Callable[[], str | None] | None = None,
        progress: Callable[[str, dict[str, cm.Measured]], None] | None = None,
        vcm: dict[str, cm.Measured] | None = None,
    ) -> Commissioning:
        model = model or NominalModel.reference()
        return cls(LockstepBench(stage, config, model, stop), config, model, progress, vcm)

    @property
    def stage_time_s(self) -> float:
        return self.bench.stage_time_s

    def centre(self, target_m: float, within_m: float = 60e-6) -> list[dict[str, Any]]:
        """Breakaway shots toward target_m until the table is within `within_m` of it (at most
        12): no controller needed, so a stage the nominal model drives badly gets there too. The
        shots are measurements as well (the caller may fit them)."""
        shots: list[dict[str, Any]] = []
        for _ in range(12):
            distance = target_m - self.bench.position_m
            if abs(distance) <= within_m:
                return shots
            direction = 1.0 if distance > 0 else -1.0
            # After the first shot, the ramp starts part of the way up (as the repeated
            # breakaway shots do): braked, a shot slides 60-110 um, and the ramp from zero
            # took most of each shot's 1.5-3 s.
            start_n = 0.6 * self._kv * _broke_current(shots[-1], 0.0) if shots else 0.0
            shots.append(self.bench.run("centring", "breakaway", (direction, start_n, self._kv)))
        raise CommissioningStopped(
            f"commissioning could not bring the table to {target_m * 1e6:.0f} um in 12 breakaway "
            f"shots (it is at {self.bench.position_m * 1e6:.1f} um)"
        )

    def measure(self) -> dict[str, cm.Measured]:
        m = self.model
        middle = 0.5 * (self.config.soft_min_m + self.config.soft_max_m)
        out: dict[str, cm.Measured] = {}

        def report(step: str, values: dict[str, cm.Measured]) -> None:
            fits.check_fits(values)
            out.update(values)
            if self.progress:
                self.progress(step, values)

        slides = self.centre(middle)
        rest = self.bench.run("rest", "rest")
        report("rest", fits.fit_rest(rest["trace"]))
        offset = out["current_offset_a"].value
        kv_m = self.vcm.get("force_constant_n_per_a")
        kv = kv_m.value if kv_m is not None else m.force_constant_n_per_a
        shots: list[dict[str, Any]] = []
        for k, direction in enumerate((1.0, -1.0, 1.0, -1.0)):
            start_n = 0.0
            if k >= 2:  # a repeat starts at 60 % of the first shot's breakaway that way
                start_n = 0.6 * kv * _broke_current(shots[k - 2], offset)
            shots.append(self.bench.run("breakaway", "breakaway", (direction, start_n, kv)))
        # The coil: steps of under half the static friction's current, the table held.
        broke_current = min(_broke_current(s, offset) for s in shots)
        volts = 0.4 * broke_current * m.resistance_ohm
        report(*self._coil(volts, offset))
        r_ohm = out["coil_resistance_ohm"].value
        if self.vcm:
            report("vcm", self.vcm)
        damping_m = self.vcm.get("vcm_damping_ns_per_m")
        damping = damping_m.value if damping_m is not None else m.damping_ns_per_m
        static_n = max(kv * _broke_current(s, offset) for s in shots)
        traces = [s["trace"] for s in [*slides, *shots]]
        report(*self._sliding(traces, offset, kv, damping, r_ohm, static_n, middle))
        static: dict[str, list[cm.Measured]] = {}
        for s in shots:
            for key, value in fits.fit_breakaway(s, offset, kv).items():
                static.setdefault(key, []).append(value)
        report("breakaway", {k: _mean(v) for k, v in static.items()})
        self.centre(middle)
        hold = SWITCHING_TUNINGS["hybrid"].ifc.hold_thrust_fraction
        resolution = out["sensor_resolution_m"].value or m.sensor_resolution_m
        for direction, name in ((1.0, "forward"), (-1.0, "backward")):
            friction = out[f"kinetic_friction_{name}_n"].value
            volts = hold * friction * r_ohm / kv
            report(*self._pulse_law(volts, direction, name, resolution, middle))
        return out

    def _coil(self, volts: float, offset_a: float) -> tuple[str, dict[str, cm.Measured]]:
        """The coil's R and L from its steps, and while their fit is too uncertain (a stage of
        little friction steps its coil by a few current counts), the steps again, up to
        cm.COIL_SERIES series fitted together."""
        dt = self.bench.tick_s
        traces: list[cm.Trace] = []
        fit: dict[str, cm.Measured] = {}
        for series in range(1, cm.COIL_SERIES + 1):
            step = "coil" if series == 1 else f"coil, steps {series}"
            traces.append(self.bench.run(step, "coil", (volts,))["trace"])
            fit = fits.fit_coil(cm.Trace.joined(traces), offset_a, dt)
            problem = fits.fit_problem(fit)
            if problem is None:
                return step, fit
            if self.progress and series < cm.COIL_SERIES:
                self.progress(f"coil: {problem}; the steps again ({series + 1} series)", {})
        return f"coil, steps {cm.COIL_SERIES}", fit  # check_fits names what is still poor

    def _sliding(
        self,
        traces: list[cm.Trace],
        offset_a: float,
        kv: float,
        damping: float,
        r_ohm: float,
        static_n: float,
        middle_m: float,
    ) -> tuple[str, dict[str, cm.Measured]]:
        """The mass and the kinetic friction from every slide so far, and while their fit fails
        or is too uncertain, a pair of slides more (forward, backward) at a thrust above the
        static friction measured, up to cm.SLIDE_PAIRS pairs. A coil that cannot push the table
        past its static friction by a margin at the drive limit is a stage refused, with both
        figures."""
        dt = self.bench.tick_s
        limit_v = self.model.vcm_voltage_limit_v
        limit_n = kv * limit_v / r_ohm
        problem = ""
        for pair in range(cm.SLIDE_PAIRS + 1):
            step = "sliding" if pair == 0 else f"sliding, slides {pair}"
            try:
                fit = fits.fit_sliding(traces, offset_a, kv, damping, dt)
                problem = fits.fit_problem(fit) or ""
            except cm.CommissioningError as exc:
                problem = str(exc)
            if not problem:
                return step, fit
            if pair == cm.SLIDE_PAIRS:
                break
            thrust_n = min(cm.SLIDE_OVER_STATIC * static_n, cm.SLIDE_DRIVE_FRACTION * limit_n)
            if thrust_n < cm.SLIDE_MIN_OVER_STATIC * static_n:
                raise cm.CommissioningError(
                    f"{problem}; and the coil cannot slide the table faster: at the drive limit "
                    f"({limit_v:g} V over {r_ohm:.3g} ohm at {kv:.3g} N/A) it gives "
                    f"{limit_n:.2f} N against {static_n:.2f} N measured at breakaway: a stage "
                    "this controller cannot drive"
                )
            if self.progress:
                why = problem.removeprefix("sliding: ")
                self.progress(
                    f"sliding: {why}; slides {pair + 1} forward and backward at {thrust_n:.2f} N",
                    {},
                )
            amps = thrust_n / kv
            span = self.config.soft_max_m - self.config.soft_min_m
            for direction, way in ((1.0, "forward"), (-1.0, "backward")):
                # from a quarter of the range in, toward the far side: room to brake
                moved = self.centre(middle_m - direction * 0.25 * span)
                traces += [m["trace"] for m in moved]
                args = (direction, amps * r_ohm, offset_a, amps)
                shot = self.bench.run(f"sliding, slide {pair + 1} {way}", "slide", args)
                traces.append(shot["trace"])
        raise cm.CommissioningError(
            f"{problem} (after {cm.SLIDE_PAIRS} pairs of slides at up to "
            f"{min(cm.SLIDE_OVER_STATIC * static_n, cm.SLIDE_DRIVE_FRACTION * limit_n):.2f} N)"
        )

    def _pulse_law(
        self, volts: float, direction: float, name: str, resolution_m: float, middle_m: float
    ) -> tuple[str, dict[str, cm.Measured]]:
        """The PZT's step law one way: a pulse series, and while its fit is too uncertain (a
        short or soft stack steps by a few counts) more series at higher amplitudes, every
        step fitted together. Past cm.PULSE_SERIES the law keeps its nominal value, marked so
        (the IFC learns the step online from there)."""
        full_v = self.model.pzt_voltage_max_v
        amplitudes: tuple[float, ...] = cm.PULSE_AMPLITUDES_V
        steps: dict[float, list[float]] = {}
        problem = ""
        for series in range(1, cm.PULSE_SERIES + 1):
            step = f"pulses {name}" if series == 1 else f"pulses {name}, series {series}"
            if series > 1:
                self.centre(middle_m)
                amplitudes = tuple(round(f * full_v, 1) for f in cm.PULSE_MORE_FRACTIONS)
                self.bench.note(f"{step} (up to {amplitudes[-1]:g} V): {problem}")
            result = self.bench.run(step, "pulses", (volts, direction, *amplitudes))
            for amplitude, seen in result["steps"].items():
                steps.setdefault(amplitude, []).extend(seen)
            try:
                fit = fits.fit_pulses({"steps": steps, "direction": direction}, resolution_m)
            except cm.CommissioningError as exc:
                problem = str(exc)
                continue
            found = fits.fit_problem(fit)
            if found is None:
                return step, fit
            problem = found
            if self.progress and series < cm.PULSE_SERIES:
                self.progress(f"{step}: {problem}; one series more, up to {full_v:g} V", fit)
        ifc = SWITCHING_TUNINGS["hybrid"].ifc
        why = f"not measured in {cm.PULSE_SERIES} pulse series: {problem}"
        return f"pulses {name}, kept nominal", {
            f"pzt_step_gain_{name}_m": cm.Measured(
                ifc.step_gain_m, 0.0, "m/V^1.5", source="nominal", reason=why
            ),
            f"pzt_threshold_{name}_v": cm.Measured(
                ifc.threshold_v, 0.0, "V", source="nominal", reason=why
            ),
        }

    def commission(self, stage: str, controller: str, old: NominalModel) -> StageProfile:
        """The whole sequence: measure, tune the gains on a plant built from the measurements,
        validate on the stage against `old` (the model the axis ran on). The profile says which
        model the validation kept."""
        measured = self.measure()
        created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        profile = StageProfile(
            created=created,
            stage=stage,
            controller=controller,
            stage_time_s=0.0,
            measured=measured,
        )
        measured_only = model_from_profile(profile, old)
        candidates = [measured_only]
        tuned_profile = profile
        if controller in SWITCHING_TUNINGS:
            noise = measured.get("sensor_noise_m")
            plant = tune.plant_from_model(measured_only, noise.value if noise else None)
            self.bench.note("tuning")
            tuned = tune.tune(measured_only, plant, controller=controller)
            if tuned["gains"]:
                tuned_profile = dataclasses.replace(profile, gains=tuned["gains"])
                candidates.insert(0, model_from_profile(tuned_profile, old))
            if self.progress:
                self.progress(
                    "tuning",
                    {
                        name: cm.Measured(value, 0.0, tune.UNITS[name])
                        for name, value in tuned["gains"].items()
                    },
                )
        # The tuned model first; the measured one as it is if the stage finds the tuned worse
        # (the tuning's plant has the reference's PZT mechanics: on a stack 5 times softer the
        # tuned gains settled fewer moves).
        chosen, validation = self.validate(candidates, old)
        validation["gains_kept"] = chosen == 0 and tuned_profile is not profile
        if chosen is not None and candidates[chosen] is not measured_only:
            profile = tuned_profile
        return dataclasses.replace(
            profile,
            stage_time_s=self.stage_time_s,
            model="commissioned" if chosen is not None else "nominal",
            validation=validation,
        )

    def validate(
        self, candidates: list[NominalModel], old: NominalModel, count: int = 12, seed: int = 7
    ) -> tuple[int | None, dict[str, Any]]:
        """The same random moves with the model that ran before, then with each candidate in
        turn until one is better: as many settled and a median lower by VALIDATION_MARGIN_S (a
        tie keeps what ran: no change without a gain to show for it). Which one (None: none),
        and the figures."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        lo, hi = cfg.soft_min_m + 40e-6, cfg.soft_max_m - 40e-6
        targets = [float(t) for t in rng.uniform(lo, hi, count)]
        window = VALIDATION_WINDOW_S

        def settled(times: list[float]) -> int:
            return sum(t <= window for t in times)

        before = self.bench.moves(old, targets, window)
        figures: dict[str, Any] = {
            "moves": count,
            "nominal_median_s": float(np.median(before)),
            "nominal_settled": settled(before),
        }
        for k, candidate in enumerate(candidates):
            after = self.bench.moves(candidate, targets, window)
            figures["commissioned_median_s"] = float(np.median(after))
            figures["commissioned_settled"] = settled(after)
            figures["candidates_tried"] = k + 1
            faster = np.median(after) < np.median(before) - VALIDATION_MARGIN_S
            if settled(after) >= settled(before) and faster:
                figures["kept"] = True
                return k, figures
        figures["kept"] = False
        return None, figures


def _broke_current(shot: dict[str, Any], offset_a: float) -> float:
    """The coil current (less the monitor's offset) as the shot's table started to slide."""
    return abs(shot["trace"].current_a[shot["broke_at"] - 5] - offset_a)


def _mean(values: list[cm.Measured]) -> cm.Measured:
    v = [m.value for m in values]
    mean = sum(v) / len(v)
    spread = (sum((x - mean) ** 2 for x in v) / max(len(v) - 1, 1)) ** 0.5
    err = max(max(m.uncertainty for m in values) / len(v) ** 0.5, spread / len(v) ** 0.5)
    return cm.Measured(mean, err, values[0].unit)
