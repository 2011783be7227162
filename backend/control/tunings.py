"""Named tunings of the controllers: `paper` (the paper's own choices), `hybrid` (the project's
best), `pid` (the VCM-only baseline)."""

from __future__ import annotations

from backend.control.ifc import IfcTuning
from backend.control.rough import RoughTuning
from backend.control.switching import SwitchingTuning

COIL_TIME_CONSTANT_S = 0.094 / 3.657

PAPER = SwitchingTuning(
    name="paper",
    observer_bandwidth_rad_s=150.0,
    switch_error_m=10e-6,
    standstill_m_per_s=20e-6,
    standstill_ticks=10,
    rough=RoughTuning(
        pole_rad_s=60.0,
        switching_gain_v=5.0,
        boundary_layer=0.45,
        profile="triple-pole",
        profile_pole_rad_s=8.0,
        max_speed_m_s=0.0,
        max_accel_m_s2=0.0,
        breakaway_margin=1.02,
        breakaway_ramp_n_per_s=5.0,
        breakaway_distance_m=3e-6,
        breakaway_speed_m_s=1e-3,
        forcing_time_constant_s=COIL_TIME_CONSTANT_S,
    ),
    ifc=IfcTuning(
        pzt_period_ticks=10,
        pulse_width_s=2e-3,
        hold_thrust_fraction=2.2 / 2.5,
        trim_limit_fraction=2.2 / 2.5,
        aim_fraction=0.6,
        aim_beyond_m=0.0,
        threshold_v=7.0,
        step_gain_m=2.1e-9,
        settle_ticks=80,
        forcing_time_constant_s=COIL_TIME_CONSTANT_S,
        trim_gain=0.5,
        lock_tolerance_m=1.5e-9,
        average_ticks=8,
        fine_band_m=30e-9,
        fine_average_ticks=16,
    ),
)

HYBRID = SwitchingTuning(
    name="hybrid",
    observer_bandwidth_rad_s=500.0,
    switch_error_m=4e-6,
    standstill_m_per_s=50e-6,
    standstill_ticks=4,
    rough=RoughTuning(
        pole_rad_s=80.0,
        switching_gain_v=5.0,
        boundary_layer=0.45,
        profile="quintic",
        profile_pole_rad_s=0.0,
        max_speed_m_s=8e-3,
        max_accel_m_s2=0.5,
        breakaway_margin=1.05,
        breakaway_ramp_n_per_s=20.0,
        breakaway_distance_m=3e-6,
        breakaway_speed_m_s=1e-3,
        forcing_time_constant_s=4e-3,
    ),
    ifc=IfcTuning(
        pzt_period_ticks=4,
        pulse_width_s=1e-3,
        hold_thrust_fraction=0.78,
        trim_limit_fraction=0.84,
        aim_fraction=1.0,
        aim_beyond_m=0.3e-6,
        threshold_v=20.0,
        step_gain_m=1.2e-9,
        settle_ticks=6,
        forcing_time_constant_s=4e-3,
        trim_gain=0.6,
        lock_tolerance_m=1.5e-9,
        average_ticks=4,
        fine_band_m=30e-9,
        fine_average_ticks=16,
    ),
)

SWITCHING_TUNINGS = {t.name: t for t in (PAPER, HYBRID)}
CONTROLLER_NAMES = ("hybrid", "paper", "pid")
