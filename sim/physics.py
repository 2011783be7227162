"""The equations of motion of the stage (spec/stage.md; paper eq. 2-4), as a pure function.

State x = (xi, xi_dot, X, X_dot, z, I) in SI units: VCM shaft position and velocity, table position
and velocity, friction bristle deflection, coil current. Inputs are the amplifier output voltages.
The compiled kernel `rhs` is what the integrator calls; `derivatives` is the same function for
Python callers (tests, scipy references, controller design).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from sim.params import (
    P_C,
    P_CS,
    P_D,
    P_FC,
    P_FS,
    P_ILIM,
    P_KM,
    P_KS,
    P_KV,
    P_L,
    P_M_SHAFT,
    P_M_TABLE,
    P_MODEL,
    P_R,
    P_S0,
    P_S1,
    P_S2,
    P_VLIM,
    P_VS,
    P_ZBA,
    StageParams,
)

XI, XI_DOT, X_TABLE, X_DOT, Z_BRISTLE, I_COIL = 0, 1, 2, 3, 4, 5
STATE_SIZE = 6
MODEL_ELASTO_PLASTIC, MODEL_LUGRE = 0, 1


@njit(cache=True, nogil=True)
def friction_rates(v: float, z: float, p: NDArray[np.float64]) -> tuple[float, float]:
    """Bristle rate dz/dt and friction force F_t at table velocity v and deflection z."""
    s0 = p[P_S0]
    fc = p[P_FC]
    ratio = v / p[P_VS]
    g = fc + (p[P_FS] - fc) * math.exp(-ratio * ratio)
    if p[P_MODEL] == MODEL_LUGRE:
        zd = v - s0 * abs(v) * z / g
    else:
        z_ss = g / s0
        z_ba = p[P_ZBA] * fc / s0
        az = abs(z)
        if (v > 0.0 and z <= 0.0) or (v < 0.0 and z >= 0.0) or v == 0.0 or az <= z_ba:
            alpha = 0.0
        elif az >= z_ss:
            alpha = 1.0
        else:
            alpha = 0.5 * (1.0 + math.sin(math.pi * (az - 0.5 * (z_ss + z_ba)) / (z_ss - z_ba)))
        zd = v - alpha * s0 * abs(v) * z / g
    f_t = s0 * z + p[P_S1] * zd + p[P_S2] * v
    return zd, f_t


@njit(cache=True, nogil=True)
def rhs(
    x: NDArray[np.float64],
    v_vcm: float,
    v_pzt: float,
    p: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """dx/dt into `out`, at amplifier output voltages v_vcm (coil) and v_pzt (stack)."""
    xi_dot = x[XI_DOT]
    table_dot = x[X_DOT]
    current = x[I_COIL]
    ks = p[P_KS]
    f_v = p[P_KV] * current
    f_p = ks * p[P_D] * v_pzt
    f_k = ks * (x[X_TABLE] - x[XI]) + p[P_CS] * (table_dot - xi_dot)
    zd, f_t = friction_rates(table_dot, x[Z_BRISTLE], p)
    out[XI] = xi_dot
    out[XI_DOT] = (-p[P_C] * xi_dot + f_k - f_p + f_v) / p[P_M_SHAFT]
    out[X_TABLE] = table_dot
    out[X_DOT] = (-f_k + f_p - f_t) / p[P_M_TABLE]
    out[Z_BRISTLE] = zd
    out[I_COIL] = (v_vcm - p[P_R] * current - p[P_KM] * xi_dot) / p[P_L]


@njit(cache=True, nogil=True)
def vcm_amplifier_output(x: NDArray[np.float64], v_in: float, p: NDArray[np.float64]) -> float:
    """The voltage amplifier output: its input, saturated, and folded back at the current limit."""
    v_lim = p[P_VLIM]
    v = min(max(v_in, -v_lim), v_lim)
    current = x[I_COIL]
    i_lim = p[P_ILIM]
    if abs(current) >= i_lim:
        hold = p[P_R] * current + p[P_KM] * x[XI_DOT]
        if (current > 0.0 and v > hold) or (current < 0.0 and v < hold):
            v = hold
    return v


def derivatives(
    x: ArrayLike, v_vcm: float, v_pzt: float, params: StageParams
) -> NDArray[np.float64]:
    """dx/dt of the state x = (xi, xi_dot, X, X_dot, z, I) at fixed amplifier output voltages."""
    state = np.asarray(x, dtype=np.float64)
    if state.shape != (STATE_SIZE,):
        raise ValueError(f"x must have shape ({STATE_SIZE},), got {state.shape}")
    out = np.empty(STATE_SIZE)
    rhs(state, float(v_vcm), float(v_pzt), params.vector, out)
    return out


def presliding_model(params: StageParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(A, B) of the exactly linear dynamics while the friction stays elastic.

    With the elasto-plastic model, no plastic flow happens while |z| <= z_ba (alpha = 0): then
    dz/dt = X_dot and F_t = sigma0 z + (sigma1 + sigma2) X_dot, and dx/dt = A x + B (v_vcm, v_pzt).
    """
    p = params.vector
    m, big_m, ks, cs = p[P_M_SHAFT], p[P_M_TABLE], p[P_KS], p[P_CS]
    a = np.zeros((STATE_SIZE, STATE_SIZE))
    b = np.zeros((STATE_SIZE, 2))
    a[XI, XI_DOT] = 1.0
    a[XI_DOT, XI] = -ks / m
    a[XI_DOT, XI_DOT] = -(p[P_C] + cs) / m
    a[XI_DOT, X_TABLE] = ks / m
    a[XI_DOT, X_DOT] = cs / m
    a[XI_DOT, I_COIL] = p[P_KV] / m
    a[X_TABLE, X_DOT] = 1.0
    a[X_DOT, XI] = ks / big_m
    a[X_DOT, XI_DOT] = cs / big_m
    a[X_DOT, X_TABLE] = -ks / big_m
    a[X_DOT, X_DOT] = -(cs + p[P_S1] + p[P_S2]) / big_m
    a[X_DOT, Z_BRISTLE] = -p[P_S0] / big_m
    a[Z_BRISTLE, X_DOT] = 1.0
    a[I_COIL, XI_DOT] = -p[P_KM] / p[P_L]
    a[I_COIL, I_COIL] = -p[P_R] / p[P_L]
    b[I_COIL, 0] = 1.0 / p[P_L]
    b[XI_DOT, 1] = -ks * p[P_D] / m
    b[X_DOT, 1] = ks * p[P_D] / big_m
    return a, b
