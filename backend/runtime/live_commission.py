"""Commissioning a live axis: the job behind `POST /axes/{axis}/commission` and the page's
Commission button.

The axis's control loop runs each experiment tick by tick on its own clock (mode
`commissioning`, every reading checked against the soft limits, drives to zero at its end, on a
stop, an e-stop or a fault); the sequence and the fits run here, in a thread of the console's
process, never in the loop's tick. The validation moves are ordinary moves of the axis, first
on the model it ran on, then on the measured one. The new model is taken only if validation
finds it no worse; anything else (a stop, an e-stop, a fault, a fit too uncertain, a lost loop)
leaves the model the axis ran on in force, and says why.
"""

from __future__ import annotations

import datetime
import threading
import time
from pathlib import Path
from typing import Any

from backend.control import commissioning as cm
from backend.control.model import NominalModel
from backend.control.stage_profile import model_from_profile
from backend.hardware.stage import TICK_S
from backend.records import Mode, MoveStatus
from backend.runtime.axis import Axis, MoveRecord, NoAnswer
from backend.runtime.commission import Commissioning, CommissioningStopped

CLIENT = "commissioning"  # the client name of the validation moves (in the moves' log)
STATES = ("running", "done", "failed", "stopped")
CANCELLED = "cancelled"


class LiveBench:
    """The experiments and validation moves on a live axis (see `commission.Bench`)."""

    def __init__(self, axis: Axis, stop: Any, on_step: Any = None, on_plot: Any = None) -> None:
        self.axis = axis
        self.stop = stop  # () -> why to stop, or None
        self.on_step = on_step or (lambda _name: None)
        self.on_plot = on_plot or (lambda _plot: None)
        self.stage_s = 0.0

    @property
    def position_m(self) -> float:
        return self.axis.state().position_m

    @property
    def stage_time_s(self) -> float:
        return self.stage_s

    @property
    def tick_s(self) -> float:
        return TICK_S

    def note(self, step: str) -> None:
        self._check(step)
        self.on_step(step)

    def _check(self, name: str) -> None:
        why = self.stop()
        if why:
            raise CommissioningStopped(f"commissioning stopped in {name}: {why}")

    def run(self, name: str, kind: str, args: tuple[float, ...] = ()) -> dict[str, Any]:
        self._check(name)
        self.on_step(name)
        began = self.axis.state().time_s
        try:
            ended = self.axis.run_experiment(kind, tuple(float(a) for a in args))
        except NoAnswer as exc:
            raise CommissioningStopped(f"commissioning stopped in {name}: {exc}") from None
        self.stage_s += max(ended.stage_s - began, 0.0)
        if ended.stopped is not None or ended.result is None:
            why = "cancelled" if self.stop() == CANCELLED else ended.stopped
            raise CommissioningStopped(f"commissioning stopped in {name}: {why}")
        self._check(name)
        self.on_plot(_plot(name, ended.result))
        return ended.result

    def moves(self, model: NominalModel, targets_m: list[float], window_s: float) -> list[float]:
        self._check("validation")
        self.on_step("validation")
        self._wait_rest()
        answer = self.axis.use_model(model, self.axis.model_source)
        if not answer.ok:
            raise CommissioningStopped(f"commissioning stopped in validation: {answer.reason}")
        times = []
        for target in targets_m:
            self._check("validation")
            record = self.axis.move(target, CLIENT)
            deadline = time.monotonic() + window_s + 2.0
            while not record.finished and time.monotonic() < deadline:
                time.sleep(0.01)
            self._check("validation")
            if record.status is MoveStatus.FAILED and self.axis.state().mode is Mode.FAULT:
                self._reset_after(record)  # the model's failure: what validation measures
            elif record.status in (MoveStatus.STOPPED, MoveStatus.FAILED):
                raise CommissioningStopped(
                    f"commissioning stopped in validation: move {record.move_id} "
                    f"{record.status} ({record.reason})"
                )
            took = 2.0 * window_s
            if record.status is MoveStatus.SETTLED:  # as in lockstep: start to settled
                took = record.end_stage_s - record.start_stage_s
            self.stage_s += min(took, window_s + 2.0)
            times.append(took if took <= window_s else 2.0 * window_s)
        return times

    def _reset_after(self, record: MoveRecord) -> None:
        """A validation move the model drove into a fault (table stuck, following error): the
        move counts as not settled, the fault is reset and validation goes on, as it does in
        lockstep. A fault the reset cannot clear (the stage's own) stops commissioning."""
        self.on_step(f"validation: move {record.move_id} failed ({record.reason}); reset")
        answer = self.axis.reset()
        if not answer.ok:
            raise CommissioningStopped(
                f"commissioning stopped in validation: move {record.move_id} failed "
                f"({record.reason}) and the reset was refused: {answer.reason}"
            )
        self._wait_rest()

    def _wait_rest(self, timeout_s: float = 6.0) -> None:
        """Until the last move has ended (one that did not settle runs to its timeout)."""
        deadline = time.monotonic() + timeout_s
        while self.axis.state().mode not in (Mode.IDLE, Mode.HOLDING) and not (
            self.axis.state().mode.latched
        ):
            self._check("validation")
            if time.monotonic() > deadline:
                raise CommissioningStopped("commissioning stopped in validation: never at rest")
            time.sleep(0.02)


PLOT_POINTS = 200  # an experiment's plot on the page: at most this many points


def _plot(name: str, result: dict[str, Any]) -> dict[str, Any] | None:
    """What the page draws of an experiment: the reading and the coil current against time
    (decimated), or the pulses' steps against their amplitude."""
    trace = result.get("trace")
    if isinstance(trace, cm.Trace) and trace.position_m:
        n = len(trace.position_m)
        every = max(1, -(-n // PLOT_POINTS))
        idx = range(0, n, every)
        return {
            "experiment": name,
            "x": [round(k * TICK_S, 4) for k in idx],
            "x_unit": "s",
            "y": [round(trace.position_m[k] * 1e6, 4) for k in idx],
            "y_unit": "um",
            "y2": [round(trace.current_a[k], 4) for k in idx],
            "y2_unit": "A",
        }
    steps = result.get("steps")
    if isinstance(steps, dict):
        pairs = [(a, s) for a, ss in steps.items() for s in ss]
        return {
            "experiment": name,
            "x": [float(a) for a, _ in pairs],
            "x_unit": "V",
            "y": [round(s * 1e9, 2) for _, s in pairs],
            "y_unit": "nm",
            "y2": [],
            "y2_unit": "",
        }
    return None


class CommissionJob:
    """One commissioning of one axis, in its own thread; `view()` is its progress and result."""

    def __init__(self, axis: Axis, data_dir: Path, client: str, stage_name: str) -> None:
        self.axis = axis
        self.data_dir = data_dir
        self.client = client
        self.stage_name = stage_name
        self.state = "running"
        self.step = "starting"
        self.message: str | None = None
        self.steps: list[dict[str, Any]] = []
        self.plot: dict[str, Any] | None = None  # the last experiment's, for the page
        self.profile_path: str | None = None
        self.model: str | None = None
        self.validation: dict[str, Any] = {}
        self.started_wall = time.time()
        self.finished_wall: float | None = None
        self._cancel = threading.Event()
        self._stops, self._estops = axis.shared.stop_rung, axis.shared.estop_rung
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"commission {axis.name}")
        self._thread.daemon = True

    def start(self) -> None:
        self._thread.start()

    @property
    def running(self) -> bool:
        return self.state == "running"

    def cancel(self) -> None:
        """Stop it: the axis's stop ends the experiment under way (drives to zero, hold)."""
        self._cancel.set()
        self.axis.stop()

    def join(self, timeout_s: float | None = None) -> None:
        self._thread.join(timeout_s)

    def _why_stop(self) -> str | None:
        if self._cancel.is_set():
            return CANCELLED
        shared = self.axis.shared
        if shared.estop_rung != self._estops:
            return "e-stop"
        if shared.stop_rung != self._stops:
            return "stop"
        return None

    def _progress(self, step: str, values: dict[str, cm.Measured]) -> None:
        entry = {
            "step": step,
            "values": {k: m.as_dict() for k, m in values.items()},
        }
        with self._lock:
            self.steps.append(entry)

    def _on_step(self, name: str) -> None:
        self.step = name

    def _on_plot(self, plot: dict[str, Any] | None) -> None:
        if plot is not None:
            self.plot = plot

    def _run(self) -> None:
        axis = self.axis
        old_model, old_source = axis.model, axis.model_source
        bench = LiveBench(axis, self._why_stop, self._on_step, self._on_plot)
        sequence = Commissioning(bench, axis.config, old_model, progress=self._progress)
        state, message = "failed", None
        try:
            profile = sequence.commission(self.stage_name, axis.config.controller, old_model)
            validation = profile.validation
            kept = profile.model == "commissioned"
            new_model = model_from_profile(profile, old_model)
            created = profile.created
            folder = self.data_dir / "profiles"
            folder.mkdir(parents=True, exist_ok=True)
            stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
            path = folder / f"{axis.name}-{stamp}.toml"
            for n in range(2, 100):  # another in the same second is not overwritten
                if not path.exists():
                    break
                path = folder / f"{axis.name}-{stamp}-{n}.toml"
            profile.save(path)
            if kept:
                source = f"profile {path} (commissioned model, {created})"
                answer = self._use_at_rest(new_model, source)
            else:
                answer = self._use_at_rest(old_model, old_source)
            if not answer.ok:
                raise CommissioningStopped(f"the new model was not taken: {answer.reason}")
            self.profile_path, self.model, self.validation = str(path), profile.model, validation
            state = "done"
            message = (
                f"commissioned in {bench.stage_time_s:.1f} s of stage time: "
                + ("the measured model is in use" if kept else "the model before is kept")
                + f" (validation medians {validation['nominal_median_s']:.3f} s before, "
                f"{validation['commissioned_median_s']:.3f} s measured); profile {path}"
            )
        except CommissioningStopped as exc:
            state, message = "stopped", str(exc)
        except cm.CommissioningError as exc:
            state, message = "failed", str(exc)
        except Exception as exc:  # a defect: said, and the axis left as it was
            state, message = "failed", f"commissioning failed: {type(exc).__name__}: {exc}"
        finally:
            if state != "done":
                self._restore(old_model, old_source)
            self.message = message
            self.finished_wall = time.time()
            self.state = state

    def _use_at_rest(self, model: NominalModel, source: str, timeout_s: float = 3.0) -> Any:
        """The model, taken at rest: a table holding after its last validation move re-trims
        in precision now and then (a creep of a count), and the servo refuses a new model
        meanwhile ("only at rest"), so wait for rest and ask again, within timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            answer = self.axis.use_model(model, source)
            mode = self.axis.state().mode
            if answer.ok or mode.latched or time.monotonic() > deadline:
                return answer
            time.sleep(0.02)

    def _restore(self, model: NominalModel, source: str) -> None:
        """The model the axis ran on, again (validation may have left the measured one)."""
        if self.axis.model is model:
            return
        for _ in range(50):  # a stop under way: at rest within a second or so
            try:
                if self.axis.use_model(model, source).ok:
                    return
            except NoAnswer:
                return
            time.sleep(0.1)

    def view(self) -> dict[str, Any]:
        with self._lock:
            steps = list(self.steps)
        return {
            "axis": self.axis.name,
            "state": self.state,
            "step": self.step,
            "message": self.message,
            "client": self.client,
            "started": self.started_wall,
            "finished": self.finished_wall,
            "steps": steps,
            "plot": self.plot,
            "profile": self.profile_path,
            "model": self.model,
            "validation": self.validation,
        }
