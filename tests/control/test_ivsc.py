"""The IVSC law alone, on the paper's eq. 9 plant: x3' = -a2 x2 - a3 x3 + b U, with exact states,
a quintic reference (hybrid limits: 8 mm/s, 0.5 m/s^2) and the hybrid gains (lambda = 80 rad/s,
K_sw = 5 V, phi = 0.45), sampled at 1 ms.

Friction. The linear plant has none (d = 0), so the law is given the matching model: Table 1 with
F_c = F_s = 0, which makes its friction feedforward (R / K_v) F_t_hat vanish and leaves the law of
eq. 9 (equivalent control plus boundary-layer supervisor) to be judged on its own. The two other
readings are not honest tests of a linear loop: left in, the feedforward is 2.7 V of phantom
friction whose sign follows the controller's own logic (the error sign at rest), kicked through a
6.4x coil-forcing lead; a plant term d(t) built to cancel it would be a "friction" that pushes the
table forward while it moves forward, which no friction does. The feedforward's own logic is
tested separately below.

The plant is integrated exactly (matrix exponential, zero-order hold over each 1 ms sample).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from backend.control.ivsc import Ivsc
from backend.control.model import NominalModel
from backend.control.profile import QuinticProfile
from backend.control.tunings import HYBRID

DT_S = 1e-3
REF = NominalModel.reference()
LINEAR = dataclasses.replace(REF, coulomb_friction_n=0.0, static_friction_n=0.0)
ROUGH = HYBRID.rough
HOLD_S = 0.3  # after the reference ends


@dataclasses.dataclass
class Track:
    error_m: np.ndarray  # r - x1 at each sample
    u_v: np.ndarray
    final_error_m: float
    final_velocity_m_s: float

    def chatter_rms_v(self, last: int = 200) -> float:
        """RMS of the sample-to-sample change of U over the last samples."""
        du = np.diff(self.u_v)[-last:]
        return float(np.sqrt(np.mean(du**2)))

    def du_sign_changes(self) -> int:
        """Reversals of Delta U (changes under 1 uV ignored): a chattering drive reverses
        every sample, a smooth one a handful of times per move."""
        du = np.diff(self.u_v)
        du = du[np.abs(du) > 1e-6]
        return int(np.sum(np.diff(np.sign(du)) != 0))


def zoh_plant(a2: float, a3: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -a2, -a3]])
    m = np.zeros((4, 4))
    m[:3, :3] = a * DT_S
    m[:3, 3] = np.array([0.0, 0.0, b]) * DT_S
    e = expm(m)
    return e[:3, :3], e[:3, 3]


def track(
    distance_m: float,
    plant: tuple[float, float, float] = (REF.a2, REF.a3, REF.b),
    boundary_layer: float = ROUGH.boundary_layer,
    load_n: float = 0.0,
) -> Track:
    """The move on the plant; load_n is a constant force on the table that the law does not
    know (eq. 9's d = R / (M_t L) load_n, entered as the coil voltage that would cancel it)."""
    load_v = REF.resistance_ohm / REF.force_constant_n_per_a * load_n
    ad, bd = zoh_plant(*plant)
    law = Ivsc(
        LINEAR,
        ROUGH.pole_rad_s,
        ROUGH.switching_gain_v,
        boundary_layer,
        DT_S,
        ROUGH.forcing_time_constant_s,
    )
    ref = QuinticProfile()
    duration = QuinticProfile.duration(distance_m, ROUGH.max_speed_m_s, ROUGH.max_accel_m_s2, 0.02)
    ref.plan(0.0, 0.0, distance_m, duration)
    x = np.zeros(3)
    law.start(0.0, 0.0, 0.0, 1.0 if distance_m > 0 else -1.0, 0.0)
    n = round((duration + HOLD_S) / DT_S)
    error, u = np.empty(n), np.empty(n)
    for k in range(n):
        ref.sample(k * DT_S)
        u[k] = law.update(ref.r, ref.v, ref.a, ref.j, float(x[0]), float(x[1]), float(x[2]))
        error[k] = ref.r - x[0]
        x = ad @ x + bd * (u[k] - load_v)
    return Track(error, u, float(distance_m - x[0]), float(x[1]))


DISTANCES_M = [1e-6, 10e-6, 100e-6, 450e-6, -250e-6]


@pytest.mark.parametrize("distance_m", DISTANCES_M)
def test_tracks_the_quintic_on_the_nominal_linear_plant(distance_m: float) -> None:
    run = track(distance_m)
    peak = np.abs(run.error_m).max()
    assert peak < 1e-6  # never more than 1 um behind the reference (0.6 um at worst, 100 um)
    assert peak < 0.03 * abs(distance_m)  # nor more than 3 % of the move
    assert abs(run.final_error_m) < 1e-12  # 300 ms after the reference ended: under 1 pm
    assert abs(run.final_velocity_m_s) < 1e-9
    assert np.abs(run.u_v).max() < 10.0  # within the drive, not saturated
    # no chattering: U settles to a constant, Delta U reverses a handful of times in the move
    assert run.chatter_rms_v() < 1e-6
    assert run.du_sign_changes() <= 6


@pytest.mark.parametrize("scale", [(1.2, 1.2, 0.8), (0.8, 0.8, 1.2)])
@pytest.mark.parametrize("distance_m", [100e-6, -250e-6, 450e-6])
def test_robust_to_20_percent_plant_mismatch(
    scale: tuple[float, float, float], distance_m: float
) -> None:
    """a2, a3 and b off by 20 % (mass, coil resistance): the supervisor and the integral keep
    the error within 1.5 um, the end exact, and the boundary layer the drive smooth."""
    plant = (REF.a2 * scale[0], REF.a3 * scale[1], REF.b * scale[2])
    run = track(distance_m, plant)
    assert np.abs(run.error_m).max() < 1.5e-6
    assert abs(run.final_error_m) < 1e-12
    assert run.chatter_rms_v() < 1e-6
    assert run.du_sign_changes() <= 8


@pytest.mark.parametrize("load_n", [0.485, -0.485])
@pytest.mark.parametrize("distance_m", [100e-6, -250e-6])
def test_integral_action_removes_an_unknown_constant_load(load_n: float, distance_m: float) -> None:
    """A stage tilted by 3 degrees: M_t g sin 3 deg = 0.485 N along the axis, unknown to the
    law. It lags by up to 2 um while the load is taken up, then the integral brings the error to
    zero (without it the table would stop 2 um off)."""
    run = track(distance_m, load_n=load_n)
    assert np.abs(run.error_m).max() < 2.5e-6
    assert abs(run.final_error_m) < 1e-12
    assert run.chatter_rms_v() < 1e-6


def test_without_the_boundary_layer_the_same_measure_sees_chattering() -> None:
    """The chattering measure is not blind: with phi -> 0 the supervisor is a relay and U
    swings by volts every sample (that is what phi = 0.45 prevents)."""
    run = track(100e-6, (REF.a2 * 1.2, REF.a3 * 1.2, REF.b * 0.8), boundary_layer=1e-3)
    assert run.chatter_rms_v() > 5.0
    assert run.du_sign_changes() > 200


# --- The friction feedforward ---------------------------------------------------------------


def feedforward_v(r_v: float, x2: float, error_m: float, samples: int = 200) -> float:
    """The friction part of U_eq at steady inputs: the same law with and without a friction
    model, fed the same samples (the coil-forcing lead has settled after 200 ms)."""
    laws = [Ivsc(m, 80.0, 5.0, 0.45, DT_S, 4e-3) for m in (REF, LINEAR)]
    for law in laws:
        law.start(0.0, 0.0, 0.0, 1.0, 0.0)
        for _ in range(samples):
            law.update(error_m, r_v, 0.0, 0.0, 0.0, x2, 0.0)
    return laws[0].u_eq - laws[1].u_eq


R_OVER_KV = REF.resistance_ohm / REF.force_constant_n_per_a  # 0.908 V/N


def test_feedforward_at_rest_is_static_friction_toward_the_target() -> None:
    """At rest the table is about to move the way it is pushed: (R / K_v) F_s = 2.72 V."""
    assert feedforward_v(0.0, 0.0, 2e-6) == pytest.approx(R_OVER_KV * 3.0, rel=1e-6)
    assert feedforward_v(0.0, 0.0, -2e-6) == pytest.approx(-R_OVER_KV * 3.0, rel=1e-6)


def test_feedforward_while_sliding_is_the_stribeck_curve_along_the_reference() -> None:
    """While the reference moves, the sign follows it even if the table bounces backward; the
    size follows the Stribeck curve at the table's speed (5 mm/s: Coulomb, 2.27 V)."""
    assert feedforward_v(5e-3, 5e-3, 0.0) == pytest.approx(R_OVER_KV * 2.5, rel=1e-6)
    bounced = feedforward_v(2e-3, -1e-3, 0.0)
    assert bounced == pytest.approx(R_OVER_KV * REF.stribeck(1e-3), rel=1e-6)
    assert bounced > 0.0
    assert feedforward_v(-2e-3, -1e-3, 0.0) == pytest.approx(-bounced, rel=1e-9)
