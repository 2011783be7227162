"""The servo, the one tick that runs live and in scenarios: resets that say why they refuse,
limits that cannot be narrowed under the stage, and a board on its own clock that carries the
table through a late host on the plan it was sent."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from backend.control import fits
from backend.control.model import NominalModel
from backend.records import Mode
from backend.runtime import commands as cmd
from backend.scenario.commission import bench_plants
from tests.runtime.harness import BoardRun, Lockstep


def test_a_reset_while_the_stage_still_reports_the_fault_is_refused_saying_why() -> None:
    run = Lockstep(start_m=100e-6)
    run.settle(150e-6)
    run.command(cmd.InjectFault("amplifier_overload"))
    run.ticks(2)
    assert run.servo.mode == Mode.FAULT and "amplifier overload" in (run.servo.fault or "")
    answer = run.reset()
    assert not answer.ok and answer.mode == Mode.FAULT
    assert answer.reason == "reset refused: the stage still reports amplifier overload"
    run.ticks(20)
    assert run.servo.mode == Mode.FAULT and run.stage.vcm_voltage_v == 0.0
    run.command(cmd.ClearFaults())
    answer = run.reset()
    assert answer.ok and answer.mode == Mode.IDLE
    assert run.settle(120e-6).status == "settled"


def test_a_reset_with_nothing_to_reset_says_so_and_changes_nothing() -> None:
    run = Lockstep(start_m=100e-6)
    run.settle(110e-6)
    answer = run.reset()
    assert answer.ok and answer.reason == "nothing to reset" and answer.mode == Mode.HOLDING


def test_limits_that_exclude_where_the_stage_rests_are_refused() -> None:
    run = Lockstep(start_m=100e-6)
    run.settle(100e-6)
    answer = run.configure(soft_min_m=200e-6, soft_max_m=300e-6)
    assert not answer.ok
    assert answer.reason is not None and "the stage is at 100.0 um" in answer.reason
    assert run.servo.config.soft_min_m == -5e-6  # nothing changed
    assert run.configure(soft_min_m=50e-6, soft_max_m=300e-6).ok


def test_limits_narrowed_under_a_move_to_a_target_outside_them_are_refused_naming_it() -> None:
    run = Lockstep(start_m=100e-6)
    move_id = run.move(400e-6)
    run.ticks(30)
    answer = run.configure(soft_max_m=200e-6)
    assert not answer.ok and answer.reason is not None
    assert f"move {move_id} to 400.0 um is under way" in answer.reason
    ended = run.settle(400e-6)
    assert ended.status == "settled"
    # Narrowing that keeps the target inside is taken at once.
    assert run.configure(soft_max_m=450e-6).ok


def test_the_controller_changes_only_at_rest() -> None:
    run = Lockstep(start_m=100e-6)
    run.move(300e-6)
    run.ticks(20)
    answer = run.configure(controller="paper")
    assert not answer.ok and "only at rest" in (answer.reason or "")
    run.until(lambda s: s.mode == Mode.HOLDING, 3.0, "holding")
    assert run.configure(controller="pid").ok
    assert run.servo.controller.name == "pid"


def test_a_move_outside_the_servos_own_limits_is_refused_even_if_the_api_let_it_through() -> None:
    run = Lockstep(start_m=100e-6)
    ended = run.settle(486e-6)
    assert ended.status == "failed" and "outside the soft limits" in (ended.reason or "")
    assert run.servo.mode == Mode.IDLE


# --- a board on its own clock, a late host -------------------------------------------------------
def _host_late(every: int, length: int) -> object:
    return lambda tick: every > 0 and tick % every < length


@pytest.mark.parametrize(("every", "length"), [(150, 30), (400, 48)])
def test_the_plan_carries_the_table_through_a_late_host_and_every_move_settles(
    every: int, length: int
) -> None:
    """The host late by `length` ms every `every` ms, anywhere in the moves (breakaway, rough,
    precision): the board plays the predicted commands, and every move settles to 10 nm."""
    run = BoardRun(start_m=250e-6, seed=1, late=_host_late(every, length))  # type: ignore[arg-type]
    rng = np.random.default_rng(4)
    for target in rng.uniform(20e-6, 480e-6, size=8):
        ended = run.settle(float(target), seconds=2.0)
        assert ended.status == "settled", (target, ended, run.servo.fault)
        run.ticks(200)
    assert run.servo.fault is None
    links = run.stage.link_stats()
    assert max(links["horizon_depths"]) >= length - 1  # the board played that far ahead


def test_every_pulse_the_controller_counted_was_fired_once_none_decided_on_stale_readings() -> None:
    run = BoardRun(start_m=250e-6, seed=2, late=_host_late(37, 9))  # type: ignore[arg-type]
    for target in (252.003e-6, 251.07e-6, 253.5e-6):
        assert run.settle(target, seconds=2.0).status == "settled"
    assert run.servo.controller.pulses > 0
    fired = run.board.pulses_fired
    assert run.servo.controller.pulses == fired + run.board.pulses_dropped
    assert run.board.pulses_dropped == run.stage.pulses_dropped


def test_a_host_that_is_always_late_faults_saying_so_before_the_table_runs_away() -> None:
    run = BoardRun(start_m=250e-6, late=lambda tick: tick % 12 != 0)  # one exchange in 12 ms
    move_id = run.move(400e-6)
    run.until(lambda s: s.mode == Mode.FAULT, 1.0, "in fault")
    assert "too slow for a board on its own clock" in (run.servo.fault or "")
    ended = run.ended(move_id)
    assert ended is not None and ended.status == "failed"
    _, cols = run.ring.read(0)
    assert np.nanmax(cols["position_um"]) < 420.0


@pytest.mark.parametrize(
    ("start_um", "offset_ticks", "gap_ticks"), [(50, 230, 1), (400, 138, 0), (400, 391, 2)]
)
def test_stops_landing_anywhere_in_a_paper_move_never_read_as_a_stuck_table(
    start_um: float, offset_ticks: int, gap_ticks: int
) -> None:
    """Stop a paper-tuning move at some tick, start the move back, stop that one too: on a busy
    machine stops land at any phase of a move. These phases left the learned friction low, and
    the stall was judged against it: "table stuck ... at 3.0 N", the static friction itself."""
    start, there = start_um * 1e-6, (450.0 - start_um) * 1e-6
    run = Lockstep(start_m=start, controller="paper", seed=offset_ticks + gap_ticks)
    run.move(there)
    run.ticks(offset_ticks)
    run.command(cmd.Stop())
    run.ticks(gap_ticks)
    run.move(start)
    run.ticks(300)
    run.command(cmd.Stop())
    run.ticks(600)
    assert run.servo.mode != Mode.FAULT, run.servo.fault


@pytest.mark.parametrize("seed", [8, 14, 19, 22, 32, 34, 44, 0, 1])
def test_a_long_move_right_after_a_short_one_stays_within_reach_of_its_reference(
    seed: int,
) -> None:
    """80 -> 450 um just after 50 -> 80 um: the table sticks again at the start of tracking
    while the reference runs on. It used to lurch after it at 11 mm/s and run past the sensor's
    end (490 um) on these noise seeds; now it breaks away again from where it stuck, and every
    move settles with the overshoot of any other."""
    run = Lockstep(start_m=0.0, seed=seed)
    run.settle(50e-6)
    run.ticks(500)
    run.settle(80e-6)
    run.ticks(300)
    first = run.ring.next_seq
    ended = run.settle(450e-6, seconds=3.0)
    assert ended.status == "settled", (ended, run.servo.fault)
    _, cols = run.ring.read(first, run.ring.next_seq - first)
    assert cols["true_position_um"].max() < 470.0
    assert abs(run.servo.position_m - 450e-6) <= 10e-9 * (1 + 1e-6)


@pytest.mark.parametrize(("seed", "jog_ms"), [(15, 514), (0, 437), (28, 572), (31, 534)])
def test_a_stop_in_a_slow_jogs_stick_slip_halts_the_table_where_it_is(
    seed: int, jog_ms: int
) -> None:
    """A 10 um/s jog stick-slips; a stop that lands as a slip begins must not push the slip on.
    (It did: the stop's breakaway thrust and then the friction feedforward of the tracking law
    carried the table 7.4 um on, with seed 15, before it came back; the page's Escape test saw
    3.5 to 3.9 um.)"""
    run = Lockstep(start_m=100e-6, seed=seed)
    run.settle(100e-6)
    run.ticks(200)
    run.command(cmd.JogVelocity(10e-6))
    run.ticks(jog_ms)
    at_stop = run.servo.position_m
    run.command(cmd.Stop())
    positions = []
    for _ in range(1500):
        run.ticks(1)
        positions.append(run.servo.position_m)
    assert max(positions) - at_stop < 2.0e-6, f"ran {(max(positions) - at_stop) * 1e6:.2f} um on"
    assert run.servo.mode == Mode.HOLDING
    assert abs(positions[-1] - at_stop) < 0.1e-6


@pytest.mark.parametrize(
    ("plant", "velocity_um_s"),
    [
        ("reference", 10.0),
        ("reference", -50.0),
        ("reference", 100.0),
        ("PZT stroke x0.4", 10.0),
        ("friction x2", -50.0),
    ],
)
def test_a_slow_jog_runs_smoothly_at_its_speed_and_a_stop_holds_where_it_was(
    plant: str, velocity_um_s: float
) -> None:
    """A jog at up to 100 um/s steps on the PZT: a straight line at its speed, and a stop holds
    where the table was. (On the VCM alone a 10 um/s jog stick-slipped 9.7 um off its line and
    a stop in a slip held 7 um from where the table had been.)"""
    run = Lockstep(start_m=200e-6, seed=4, plant=bench_plants()[plant])
    run.ticks(100)
    v = velocity_um_s * 1e-6
    positions = []
    for k in range(800):
        if k % 200 == 0:
            run.command(cmd.JogVelocity(v))  # renewed, as the page does
        run.ticks(1)
        positions.append(run.servo.position_m)
    t = np.arange(800) * 1e-3
    speed, offset = np.polyfit(t[200:], positions[200:], 1)
    off_line = np.max(np.abs(np.polyval([speed, offset], t[200:]) - positions[200:]))
    assert speed == pytest.approx(v, rel=0.05)
    assert off_line < 0.8e-6, f"{off_line * 1e6:.2f} um off a straight line"
    at_stop = run.servo.position_m
    run.command(cmd.Stop())
    after = []
    for _ in range(800):
        run.ticks(1)
        after.append(run.servo.position_m)
    moved = np.max(np.abs(np.array(after) - at_stop))
    assert moved < 0.8e-6, f"moved {moved * 1e6:.2f} um after the stop"
    assert run.servo.mode == Mode.HOLDING


@pytest.mark.parametrize("gap_at_ms", [60, 100, 150, 250])
def test_a_host_silent_mid_move_on_a_table_the_model_gets_wrong_does_not_throw_it(
    gap_at_ms: int,
) -> None:
    """45 ms without the console (inside the 50 ms horizon), anywhere in a 50 -> 450 um move, on
    a table with 30 % less friction than the model: the board plays the plan, and the plan must
    not throw the table. It did: the blind breakaway thrust and the model's friction fed forward
    ran it out of the sensor's range at up to 41 mm/s, 3 gaps in 5. Now the blind drive coasts
    the table to rest beyond 15 ms and the move settles when the console is back."""
    run = BoardRun(start_m=50e-6, seed=1)
    run.board.sim.scale_friction(0.7)
    run.settle(50e-6)
    run.ticks(100)
    silent = range(run.tick + gap_at_ms, run.tick + gap_at_ms + 45)
    run.late = lambda tick: tick in silent
    move_id = run.move(450e-6)
    positions = []
    for _ in range(gap_at_ms + 50):
        run.ticks(1)
        positions.append(run.board.sim.true_position_m)
    in_gap = positions[gap_at_ms : gap_at_ms + 45]
    assert max(in_gap) - in_gap[0] < 150e-6, f"ran {(max(in_gap) - in_gap[0]) * 1e6:.0f} um blind"
    speed_at_end = (in_gap[-1] - in_gap[-6]) / 5e-3
    assert abs(speed_at_end) < 1e-3, f"still moving at {speed_at_end * 1e3:.1f} mm/s"
    run.until(lambda _s: run.ended(move_id) is not None, 3.0, "the move ended")
    ended = run.ended(move_id)
    assert ended is not None and ended.status == "settled", (ended, run.servo.fault)


@pytest.mark.parametrize("gap_at_ms", [76, 80, 84])
def test_a_host_silent_as_a_stuck_table_breaks_away_near_the_sensor_end_does_not_run_it_out(
    gap_at_ms: int,
) -> None:
    """The compose demo's failure on CI: a move from 123.45 back to 23.45 um (33 um from the
    sensor's lower end) ended "stage fault: sensor out of range". The table sticks near the end
    of the move, the law pushes at its voltage limit, the table breaks away and lurches; a host
    silent for 45 ms then left the board playing a plan that fed friction forward along the
    reference, so the table slid on at the speed it lurched to: to -19 um with the gap 80 ms
    into the move. Now the blind plan predicts the table's speed and brakes on friction where
    the reference slows down."""
    run = BoardRun(start_m=123.45e-6, seed=1)
    run.settle(123.45e-6)
    run.ticks(100)
    silent = range(run.tick + gap_at_ms, run.tick + gap_at_ms + 45)
    run.late = lambda tick: tick in silent
    move_id = run.move(23.45e-6)
    lowest = math.inf
    for _ in range(gap_at_ms + 400):
        run.ticks(1)
        lowest = min(lowest, run.board.sim.true_position_m)
    assert 23.45e-6 - lowest < 20e-6, f"ran {(23.45e-6 - lowest) * 1e6:.1f} um past the target"
    run.until(lambda _s: run.ended(move_id) is not None, 3.0, "the move ended")
    ended = run.ended(move_id)
    assert ended is not None and ended.status == "settled", (ended, run.servo.fault)


@pytest.mark.parametrize("scale", [0.7, 1.0, 1.3])
def test_moves_stopped_midway_teach_the_friction_the_table_has(scale: float) -> None:
    """The friction the controller learns online is the plant's, whatever phase of a move a stop
    lands in. Learned sample by sample, the slips of a stick-slip read low; the estimate sank
    (to 1.8 N here, 1.0 N on a CI run) and every later long move crawled in stick-slip."""
    from dataclasses import replace

    from sim import StageParams

    ref = StageParams.reference()
    plant = replace(
        ref,
        coulomb_friction_n=scale * ref.coulomb_friction_n,
        static_friction_n=scale * ref.static_friction_n,
    )
    run = Lockstep(start_m=0.0, seed=6, plant=plant)
    rng = np.random.default_rng(6)
    for _ in range(9):  # as the API's stop tests: settle at 10 um, start to 470 um, stop
        assert run.settle(10e-6).status == "settled"
        run.move(470e-6)
        run.until(lambda s: s.mode == Mode.ROUGH, 1.0, "in rough motion")
        run.ticks(int(rng.integers(0, 400)))
        run.command(cmd.Stop())
        run.until(lambda s: s.mode == Mode.HOLDING, 3.0, "holding")
    learned = run.servo.controller.friction_estimate_n
    assert learned == pytest.approx(plant.coulomb_friction_n, rel=0.05)
    ended = run.settle(470e-6, seconds=1.5)
    assert ended.status == "settled"


def test_what_the_controller_learned_survives_a_change_of_controller() -> None:
    """On a stage with 30 % more friction than the model, the friction learned under `hybrid`
    goes on under `paper` and back, through a PID that learns nothing."""
    from dataclasses import replace

    from sim import StageParams

    ref = StageParams.reference()
    plant = replace(ref, coulomb_friction_n=3.25, static_friction_n=3.9)
    run = Lockstep(start_m=100e-6, seed=1, plant=plant)
    assert run.settle(400e-6).status == "settled"
    learned = run.servo.controller.learned()
    assert learned["coulomb_friction_n"] == pytest.approx(3.25, rel=0.03)
    for controller in ("paper", "pid", "hybrid"):
        assert run.configure(controller=controller).ok
    assert run.servo.controller.name == "hybrid"
    assert run.servo.controller.learned() == learned


# --- commissioning's experiments in the loop ---------------------------------------------------
def _experiment_ended(run: Lockstep | BoardRun, cmd_id: int) -> cmd.ExperimentEnded | None:
    for e in run.events:
        if isinstance(e, cmd.ExperimentEnded) and e.cmd_id == cmd_id:
            return e
    return None


def test_an_experiment_is_refused_while_a_move_runs_and_the_move_goes_on() -> None:
    run = Lockstep(start_m=100e-6)
    move_id = run.move(400e-6)
    run.ticks(20)
    run.command(cmd.RunExperiment(1, "rest"))
    ended = _experiment_ended(run, 1)
    assert ended is not None and ended.result is None
    assert ended.stopped == "an experiment starts only at rest; the stage is rough"
    run.until(lambda _s: run.ended(move_id) is not None, 3.0, "the move ended")
    move = run.ended(move_id)
    assert move is not None and move.status == "settled"


def test_an_experiment_without_room_to_slide_before_a_soft_limit_is_refused() -> None:
    """A breakaway 45 um from the soft limit slid at the margin too fast to brake in 20 um and
    ran to the sensor's end."""
    run = Lockstep(start_m=420e-6, seed=3)
    run.settle(440e-6)
    run.command(cmd.RunExperiment(1, "breakaway", (1.0, 0.0)))
    ended = _experiment_ended(run, 1)
    assert ended is not None and ended.result is None
    assert ended.stopped == (
        "breakaway forward needs 150 um of room toward the soft limit; 45.0 um left"
    )
    assert run.servo.mode == Mode.HOLDING
    # Away from the limit there is room: it runs, and the table stays inside.
    run.command(cmd.RunExperiment(2, "breakaway", (-1.0, 0.0)))
    assert run.servo.mode == Mode.COMMISSIONING
    run.until(lambda _s: _experiment_ended(run, 2) is not None, 5.0, "the experiment ended")
    ended = _experiment_ended(run, 2)
    assert ended is not None and ended.stopped is None and ended.result is not None
    assert ended.result["broke_at"] > 0 and run.servo.position_m < 440e-6


def test_a_stop_mid_experiment_halts_and_holds_and_an_estop_zeroes_the_drives() -> None:
    run = Lockstep(start_m=200e-6, seed=1)
    run.settle(200e-6)
    run.command(cmd.RunExperiment(1, "breakaway", (1.0, 0.0)))
    run.until(lambda s: abs(s.position_m - 200e-6) > 3e-6, 3.0, "the table sliding")
    run.command(cmd.Stop())
    ended = _experiment_ended(run, 1)
    assert ended is not None and ended.stopped == "stop" and ended.result is None
    run.until(lambda s: s.mode == Mode.HOLDING, 3.0, "holding")
    run.command(cmd.RunExperiment(2, "coil", (0.5,)))
    run.ticks(50)
    run.command(cmd.Estop())
    ended = _experiment_ended(run, 2)
    assert ended is not None and ended.stopped == "e-stop"
    run.ticks(5)
    assert run.servo.mode == Mode.ESTOP and run.stage.vcm_voltage_v == 0.0


def test_a_finished_experiment_hands_back_its_readings_and_the_model_changes_only_at_rest() -> None:
    run = Lockstep(start_m=200e-6)
    run.settle(200e-6)
    run.command(cmd.RunExperiment(1, "rest"))
    answer = run.ask(lambda i: cmd.UseModel(i, NominalModel.reference()))
    assert not answer.ok and "only at rest" in (answer.reason or "")
    run.until(lambda _s: _experiment_ended(run, 1) is not None, 1.0, "rest ended")
    ended = _experiment_ended(run, 1)
    assert ended is not None and ended.stopped is None and ended.result is not None
    assert len(ended.result["trace"].position_m) == 300
    heavier = dataclasses.replace(NominalModel.reference(), total_mass_kg=1.2)
    assert run.ask(lambda i: cmd.UseModel(i, heavier)).ok
    assert run.servo.model.total_mass_kg == 1.2
    assert run.settle(300e-6).status == "settled"


def _run_experiment(run: BoardRun | Lockstep, kind: str, args: tuple[float, ...]) -> dict[str, Any]:
    run.ticks(5)
    run.events.clear()
    run.command(cmd.RunExperiment(7, kind, args))
    run.until(lambda _s: _experiment_ended(run, 7) is not None, 5.0, f"{kind} ended")
    ended = _experiment_ended(run, 7)
    assert ended is not None and ended.stopped is None and ended.result is not None, ended
    return ended.result


def test_on_a_board_a_late_host_and_a_console_restarted_still_fire_and_measure_every_pulse() -> (
    None
):
    """A board that ran before this console fired pulses with the ids a new console starts
    from, and took none of the new ones; readings in batches (a late host) lost the pulses
    decided on the older readings; and a plan of zeros after its first tick let the board play
    a third of the coil steps at 0 V (the coil fitted 5.4 ohm for 3.66)."""
    run = BoardRun(start_m=200e-6, seed=1, late=_host_late(every=3, length=1))  # type: ignore[arg-type]
    run.board.last_pulse_id = 500  # pulses fired for a console before this one
    run.ticks(300)
    fired = run.board.pulses_fired
    steps = _run_experiment(run, "pulses", (1.5, 1.0))["steps"]
    assert run.board.pulses_fired - fired == 15
    assert all(s > 300e-9 for s in steps[80.0] + steps[120.0]), steps
    coil = _run_experiment(run, "coil", (0.5,))
    fit = fits.fit_coil(coil["trace"], 0.0, 1e-3)
    assert fit["coil_resistance_ohm"].value == pytest.approx(3.657, rel=0.05), fit
    assert fit["coil_inductance_h"].value == pytest.approx(0.094, rel=0.08), fit


def test_on_a_board_a_host_late_at_random_still_fits_the_coil_from_what_the_amplifier_gave() -> (
    None
):
    """The host late for 1-6 ms at random, a few times a step: the board played each step's
    edge some ticks after its command, never the same number twice, and a fit from the
    commands saw another coil (13.6 ohm for 3.66, seen commissioning over TCP with two CPU
    hogs). The fit takes the voltage the board reports it gave."""
    rng = np.random.default_rng(7)
    late_ticks = {
        int(t) + d
        for t in rng.choice(2000, size=150, replace=False)
        for d in range(int(rng.integers(1, 7)))
    }
    run = BoardRun(start_m=200e-6, seed=3, late=lambda tick: tick in late_ticks)
    run.ticks(300)
    coil = _run_experiment(run, "coil", (0.5,))
    fit = fits.fit_coil(coil["trace"], 0.0, 1e-3)
    assert fit["coil_resistance_ohm"].value == pytest.approx(3.657, rel=0.05), fit
    assert fit["coil_inductance_h"].value == pytest.approx(0.094, rel=0.08), fit
    assert fit["coil_resistance_ohm"].uncertainty <= 0.1 * fit["coil_resistance_ohm"].value, fit


@pytest.mark.parametrize(
    ("late_for", "phase_s"),
    [(90, 0.3e-3), (6, 0.9e-3)],
    ids=["late beyond a reply's 64 readings", "plans late in each tick"],
)
def test_on_a_board_a_busy_host_still_fits_the_coil_it_drives(
    late_for: int, phase_s: float
) -> None:
    """A host late 90 ms at a time lost the readings a reply could not carry (64), and the fit
    ran across the gaps (4.28 ohm, 62 mH for 3.66 ohm, 94 mH). A host whose plans come 0.9 ms
    into the tick changed the drive that late in it, and the reading gave the voltage at its end
    (3.88 ohm). The fit keeps to unbroken runs of ticks, and the board reports each tick's mean
    drive."""
    rng = np.random.default_rng(late_for)
    starts = range(420, 1500, 170) if late_for > 10 else rng.choice(2000, size=150, replace=False)
    late_ticks = {int(t) + d for t in starts for d in range(late_for)}
    run = BoardRun(
        start_m=200e-6,
        seed=3,
        late=lambda tick: tick in late_ticks,
        horizon_ticks=100,
        phase_s=phase_s,
    )
    run.ticks(300)
    coil = _run_experiment(run, "coil", (0.5,))
    fit = fits.fit_coil(coil["trace"], 0.0, 1e-3)
    assert fit["coil_resistance_ohm"].value == pytest.approx(3.657, rel=0.03), fit
    assert fit["coil_inductance_h"].value == pytest.approx(0.094, rel=0.06), fit


def test_on_a_board_a_host_late_for_tens_of_ticks_measures_each_pulse_under_its_thrust() -> None:
    """A host late 40 ms at a time let the board run past the three ticks of hold thrust a plan
    carries onto zeros: the table gave back its presliding while a step was measured, and
    commissioning over TCP beside the compose demo stopped on "pzt_step_gain_backward_m ... is
    a poor fit (64 % uncertain)". A repeat whose readings show a plan that old is measured
    again."""
    on_time = BoardRun(start_m=200e-6, seed=3)
    on_time.ticks(300)
    fit_on_time = fits.fit_pulses(_run_experiment(on_time, "pulses", (1.5, -1.0)), 10e-9)
    starts = range(380, 4000, 230)
    late_ticks = {t + d for t in starts for d in range(40)}
    run = BoardRun(start_m=200e-6, seed=3, late=lambda tick: tick in late_ticks, horizon_ticks=100)
    run.ticks(300)
    fired = run.board.pulses_fired
    fit = fits.fit_pulses(_run_experiment(run, "pulses", (1.5, -1.0)), 10e-9)
    assert run.board.pulses_fired - fired >= 15
    gain, expected = fit["pzt_step_gain_backward_m"], fit_on_time["pzt_step_gain_backward_m"]
    assert gain.value == pytest.approx(expected.value, rel=0.15), (fit, fit_on_time)
    fits.check_fits(fit)
