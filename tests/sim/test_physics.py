"""The plant equations (stage.md, paper eq. 2-4): sim.derivatives against hand-computed values,
and the passivity of free motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import SimStage, StageParams, derivatives
from sim.integrator import DEFAULT_ATOL, DEFAULT_RTOL, advance, linear_propagators, new_work
from sim.physics import presliding_model

# stage.md parameter table, typed in from the spec
m, M, c, L, R, K_v, K_m = 0.063, 0.881, 1.778, 0.094, 3.657, 4.029, 4.029
k_s, d = 5.0e7, 1.16e-7
c_s = 2 * 0.05 * math.sqrt(k_s * m * M / (m + M))
sigma0, sigma1, sigma2 = 1.5e6, math.sqrt(1.5e6 * (m + M)), 0.4
F_c, F_s, v_s, zba_ratio = 2.5, 3.0, 1e-3, 0.9


def hand_derivatives(x: tuple[float, ...], v_vcm: float, v_pzt: float, model: str) -> list[float]:
    """dx/dt written out from the equations of stage.md, term by term."""
    xi, xi_dot, X, X_dot, z, current = x
    g = F_c + (F_s - F_c) * math.exp(-((X_dot / v_s) ** 2))
    if model == "lugre":
        dz = X_dot - sigma0 * abs(X_dot) * z / g
    else:
        z_ss, z_ba = g / sigma0, zba_ratio * F_c / sigma0
        if np.sign(X_dot) != np.sign(z) or abs(z) <= z_ba:
            alpha = 0.0
        elif abs(z) >= z_ss:
            alpha = 1.0
        else:
            alpha = (1 + math.sin(math.pi * (abs(z) - (z_ss + z_ba) / 2) / (z_ss - z_ba))) / 2
        dz = X_dot - alpha * sigma0 * abs(X_dot) * z / g
    F_t = sigma0 * z + sigma1 * dz + sigma2 * X_dot
    F_v = K_v * current
    F_p = k_s * d * v_pzt
    F_k = k_s * (X - xi) + c_s * (X_dot - xi_dot)
    return [
        xi_dot,
        (-c * xi_dot + F_k - F_p + F_v) / m,
        X_dot,
        (-F_k + F_p - F_t) / M,
        dz,
        (v_vcm - R * current - K_m * xi_dot) / L,
    ]


def params(model: str) -> StageParams:
    return StageParams.reference().replace(friction_model=model)


def test_drives_alone_from_rest() -> None:
    """At rest, 2 V on the coil and 30 V on the stack: the first instants by hand."""
    out = derivatives(np.zeros(6), 2.0, 30.0, StageParams.reference())
    f_p = 5.0e7 * 1.16e-7 * 30.0  # 174 N of blocked PZT force
    np.testing.assert_allclose(
        out, [0.0, -f_p / 0.063, 0.0, f_p / 0.881, 0.0, 2.0 / 0.094], rtol=1e-12, atol=1e-15
    )
    assert out[1] == pytest.approx(-2761.9, rel=1e-4)
    assert out[3] == pytest.approx(197.50, rel=1e-4)
    assert out[5] == pytest.approx(21.277, rel=1e-4)


def test_presliding_deflection_reacts_with_the_bristle_spring() -> None:
    """Table held at z = 1 um, everything else still: friction pulls back with sigma0 z = 1.5 N."""
    x = (0.0, 0.0, 1e-6, 0.0, 1e-6, 0.0)
    out = derivatives(x, 0.0, 0.0, StageParams.reference())
    spring = 5.0e7 * 1e-6  # the PZT spring is stretched 1 um too: 50 N
    assert out[3] == pytest.approx((-spring - 1.5) / 0.881, rel=1e-12)
    assert out[1] == pytest.approx(spring / 0.063, rel=1e-12)
    assert out[4] == 0.0


# States chosen to cover each branch of the elasto-plastic alpha (z_ba = 1.5 um; at
# X_dot = +/-1 mm/s, z_ss = g / sigma0 = 1.789 um).
STATES = {
    "elastic": (1.0e-6, 2.0e-3, 1.2e-6, 1.0e-3, 0.5e-6, 0.3),
    "transition": (3.0e-6, 1.5e-3, 3.1e-6, 1.0e-3, 1.65e-6, 0.6),
    "plastic": (2.0e-6, 1.0e-3, 2.05e-6, 1.0e-3, 1.9e-6, 0.7),
    "transition backward": (-3.0e-6, -1.5e-3, -3.1e-6, -1.0e-3, -1.65e-6, -0.6),
    "reversing": (1.0e-6, -2.0e-3, 1.1e-6, -1.0e-3, 1.65e-6, -0.2),
    "fast slide": (50e-6, 0.12, 50.001e-6, 0.121, 1.6667e-6, 0.69),
    "stuck": (0.0, 0.0, 1.0e-6, 0.0, 1.7e-6, 0.5),
}


@pytest.mark.parametrize("model", ["elasto-plastic", "lugre"])
@pytest.mark.parametrize("name", sorted(STATES))
def test_derivatives_match_the_hand_computation(model: str, name: str) -> None:
    x = STATES[name]
    out = derivatives(np.array(x), 2.5, 40.0, params(model))
    assert out.shape == (6,)
    np.testing.assert_allclose(out, hand_derivatives(x, 2.5, 40.0, model), rtol=1e-9, atol=1e-12)


def test_the_alpha_branches_matter() -> None:
    """The transition state really is mid-way: the bristle rate differs from both limits."""
    x = STATES["transition"]
    dz = derivatives(np.array(x), 0.0, 0.0, params("elasto-plastic"))[4]
    g = 2.5 + 0.5 * math.exp(-1.0)
    z_ss, z_ba = g / 1.5e6, 2.25 / 1.5e6
    alpha = (1 + math.sin(math.pi * (1.65e-6 - (z_ss + z_ba) / 2) / (z_ss - z_ba))) / 2
    assert alpha == pytest.approx(0.529, abs=1e-3)
    assert dz == pytest.approx(1e-3 * (1 - alpha * 1.5e6 * 1.65e-6 / g), rel=1e-9)
    assert 1e-3 * (1 - 1.5e6 * 1.65e-6 / g) < dz < 1e-3
    # in the elastic and reversing states there is no plastic flow at all: dz/dt = X_dot
    for name in ("elastic", "reversing"):
        state = STATES[name]
        assert derivatives(np.array(state), 0.0, 0.0, params("elasto-plastic"))[4] == state[3]
    # LuGre has no elastic zone: it flows even at 0.5 um
    lugre_dz = derivatives(np.array(STATES["elastic"]), 0.0, 0.0, params("lugre"))[4]
    assert lugre_dz < 1e-3 * (1 - 0.15)


def test_steady_sliding_friction_is_coulomb_plus_viscous() -> None:
    """At z = z_ss and 0.121 m/s the bristles are steady and F_t = g(v) + sigma2 v."""
    v = 0.121
    z = (2.5 + 0.5 * math.exp(-((v / 1e-3) ** 2))) / 1.5e6
    x = np.array([0.0, v, 0.0, v, z, 0.0])
    out = derivatives(x, 0.0, 0.0, StageParams.reference())
    assert out[4] == pytest.approx(0.0, abs=1e-15)
    assert -out[3] * 0.881 == pytest.approx(2.5 + 0.4 * v, rel=1e-9)


def test_presliding_model_is_derivatives_while_elastic() -> None:
    p = StageParams.reference()
    a, b = presliding_model(p)
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = rng.normal(size=6) * [1e-6, 1e-3, 1e-6, 1e-3, 0.5e-6, 1.0]
        u = rng.uniform([-10.0, 0.0], [10.0, 150.0])
        np.testing.assert_allclose(
            a @ x + b @ u, derivatives(x, u[0], u[1], p), rtol=1e-9, atol=1e-9
        )


def test_derivatives_rejects_a_wrong_state_and_keeps_its_input() -> None:
    with pytest.raises(ValueError, match="shape"):
        derivatives(np.zeros(5), 0.0, 0.0, StageParams.reference())
    x = np.array(STATES["plastic"])
    before = x.copy()
    derivatives(x, 1.0, 10.0, StageParams.reference())
    np.testing.assert_array_equal(x, before)


# --- Free motion loses energy -------------------------------------------------------------------


def energy(x: np.ndarray) -> float:
    """Kinetic + spring + bristle + magnetic energy of the stage (J)."""
    xi, xi_dot, X, X_dot, z, current = x
    return (
        0.5 * m * xi_dot**2
        + 0.5 * M * X_dot**2
        + 0.5 * k_s * (X - xi) ** 2
        + 0.5 * sigma0 * z**2
        + 0.5 * L * current**2
    )


def free_run(p: StageParams, x0: np.ndarray, dt_s: float, n: int) -> np.ndarray:
    """States every dt_s from x0 with both drives at zero, through sim.integrator.advance."""
    x = x0.astype(np.float64).copy()
    work, scratch = new_work()
    phi, gamma, ab = linear_propagators(p)
    stats = np.zeros(2, dtype=np.int64)
    knots = np.zeros(4)
    out = [x.copy()]
    for i in range(n):
        advance(
            x,
            i * dt_s,
            (i + 1) * dt_s,
            0.0,
            knots,
            knots,
            0,
            p.vector,
            DEFAULT_ATOL,
            DEFAULT_RTOL,
            work,
            scratch,
            phi,
            gamma,
            ab,
            stats,
        )
        out.append(x.copy())
    return np.array(out)


def assert_never_gains_energy(states: np.ndarray) -> np.ndarray:
    e = np.array([energy(x) for x in states])
    rises = np.diff(e) - 1e-9 * e[:-1]
    assert np.all(rises <= 0.0), f"energy rose by {np.max(np.diff(e)):.3g} J"
    return e


@pytest.mark.parametrize("model", ["elasto-plastic", "lugre"])
@pytest.mark.parametrize("v0", [5e-3, 20e-3, -50e-3])
def test_free_motion_never_gains_energy(model: str, v0: float) -> None:
    states = free_run(params(model), np.array([0.0, v0, 0.0, v0, 0.0, 0.0]), 2e-5, 3000)
    e = assert_never_gains_energy(states)
    assert e[0] == pytest.approx(0.5 * 0.944 * v0**2)
    assert e[-1] < 1e-3 * e[0]  # 60 ms later nearly all of it is gone
    assert np.sign(states[-1, 2]) == np.sign(v0)  # the table slid the way it was thrown
    assert np.max(np.abs(states[:, 4])) > 1.5e-6  # past z_ba: it slid, not only presliding


def test_energy_never_rises_after_a_vcm_kick_on_the_stage() -> None:
    stage = SimStage()
    stage.set_vcm_voltage(10.0)
    stage.advance(20e-3)
    stage.set_vcm_voltage(0.0)
    states = [stage.true_state]
    for _ in range(2000):
        stage.advance(5e-5)
        states.append(stage.true_state)
    states_arr = np.array(states)
    assert states_arr[0, 3] > 1e-3  # it was sliding when the drive went to zero
    e = assert_never_gains_energy(states_arr)
    assert e[-1] < 1e-3 * e[0]
