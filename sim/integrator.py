"""Compiled integrator for the stage: exact linear steps where the physics is linear, and
Dormand-Prince 5(4) with PI step control everywhere else.

The PZT spring makes the plant stiff (a 4.6 kHz mode), which caps any explicit step near 80 us
even when nothing moves. But while the elasto-plastic friction stays elastic (|z| below the
breakaway deflection), the plant is exactly linear and time-invariant: then the state is
propagated by precomputed matrix exponentials over steps of 15.6 us to 1 ms, and checked to have
stayed elastic. Plastic slip, PZT edges and the friction's nonlinear regime go to the adaptive
Dormand-Prince stepper, whose steps never cross a corner of the piecewise-linear PZT waveform.
Compiled with numba, cached on disk, and run without the GIL so a server thread keeps running.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from sim.params import P_FC, P_ILIM, P_MODEL, P_S0, P_VLIM, P_ZBA, StageParams
from sim.physics import (
    I_COIL,
    MODEL_ELASTO_PLASTIC,
    STATE_SIZE,
    X_DOT,
    X_TABLE,
    XI,
    Z_BRISTLE,
    presliding_model,
    rhs,
    vcm_amplifier_output,
)

# Layout of the integrator's work vector (kept by the caller between calls). W_BUDGET is the
# number of steps (adaptive, linear or bookkeeping) the integrator may still take before it gives
# up and returns with the state where it stopped; negative means no limit.
W_H, W_ERR_OLD, W_STEPS, W_REJECTS, W_EVALS, W_BUDGET = 0, 1, 2, 3, 4, 5
WORK_SIZE = 6
ADVANCED, OUT_OF_BUDGET = 0, 1
H_MAX_S = 2e-4
H_START_S = 1e-6

# Absolute tolerances per state component (m, m/s, m, m/s, m, A) and the relative tolerance:
# the loosest that keep the table position within 0.1 nm of a tight Radau reference on single
# pulses and stick-slip moves (tests/sim/test_integrator.py, `piezo-console bench sim`).
DEFAULT_ATOL = np.array([1e-10, 1e-7, 1e-10, 1e-7, 1e-11, 1e-7])
DEFAULT_RTOL = 1e-8

_C2, _C3, _C4, _C5 = 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0
_A21 = 1.0 / 5.0
_A31, _A32 = 3.0 / 40.0, 9.0 / 40.0
_A41, _A42, _A43 = 44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0
_A51, _A52, _A53, _A54 = 19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0
_A61, _A62, _A63 = 9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0
_A64, _A65 = 49.0 / 176.0, -5103.0 / 18656.0
_A71, _A73, _A74 = 35.0 / 384.0, 500.0 / 1113.0, 125.0 / 192.0
_A75, _A76 = -2187.0 / 6784.0, 11.0 / 84.0
_E1, _E3, _E4 = 71.0 / 57600.0, -71.0 / 16695.0, 71.0 / 1920.0
_E5, _E6, _E7 = -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0
_BETA = 0.04
_EXPO1 = 0.2 - 0.75 * _BETA
_SAFE = 0.9
_FAC_MAX, _FAC_MIN = 5.0, 0.2  # largest growth, largest shrink of a step


@njit(cache=True, nogil=True)
def pzt_voltage(
    t: float, knots_t: NDArray[np.float64], knots_v: NDArray[np.float64], n_knots: int
) -> float:
    """The piecewise-linear PZT amplifier output at time t; zero outside the knots."""
    if n_knots < 2 or t <= knots_t[0] or t >= knots_t[n_knots - 1]:
        return 0.0
    for i in range(n_knots - 1):
        t_b = knots_t[i + 1]
        if t < t_b:
            t_a = knots_t[i]
            return knots_v[i] + (knots_v[i + 1] - knots_v[i]) * (t - t_a) / (t_b - t_a)
    return 0.0


@njit(cache=True, nogil=True)
def _eval(
    t: float,
    y: NDArray[np.float64],
    v_cmd: float,
    knots_t: NDArray[np.float64],
    knots_v: NDArray[np.float64],
    n_knots: int,
    p: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    v_vcm = vcm_amplifier_output(y, v_cmd, p)
    rhs(y, v_vcm, pzt_voltage(t, knots_t, knots_v, n_knots), p, out)


@njit(cache=True, nogil=True, inline="always")
def _time_eps(t: float) -> float:
    """Two instants closer than this are one: a relative 1e-15 (a few ulps at any stage time)."""
    return 1e-15 * max(1.0, abs(t))


@njit(cache=True, nogil=True)
def _next_stop(t: float, t_end: float, knots_t: NDArray[np.float64], n_knots: int) -> float:
    """The next waveform corner after t (one within _time_eps of t counts as passed), or t_end."""
    eps = _time_eps(t_end)
    for i in range(n_knots):
        if knots_t[i] > t + eps and knots_t[i] < t_end:
            return knots_t[i]
    return t_end


@njit(cache=True, nogil=True, inline="always")
def _spend(work: NDArray[np.float64]) -> bool:
    """Take one step from the budget; False when it is spent."""
    budget = work[W_BUDGET]
    if budget < 0.0:
        return True
    if budget < 1.0:
        return False
    work[W_BUDGET] = budget - 1.0
    return True


@njit(cache=True, nogil=True, inline="always")
def _spent(work: NDArray[np.float64]) -> bool:
    return 0.0 <= work[W_BUDGET] < 1.0


@njit(cache=True, nogil=True)
def integrate(
    x: NDArray[np.float64],
    t0: float,
    t1: float,
    v_cmd: float,
    knots_t: NDArray[np.float64],
    knots_v: NDArray[np.float64],
    n_knots: int,
    p: NDArray[np.float64],
    atol: NDArray[np.float64],
    rtol: float,
    work: NDArray[np.float64],
    k: NDArray[np.float64],
) -> float:
    """Advance x in place from t0 to t1 at VCM amplifier input v_cmd and the given PZT waveform;
    returns the time reached (t1 unless the step budget ran out).

    `work` carries the step size, statistics and the step budget between calls; `k` is scratch
    of shape (10, 6). With the budget spent it returns early, x at the time it reached.
    """
    n = STATE_SIZE
    k1, k2, k3, k4, k5, k6, k7 = k[0], k[1], k[2], k[3], k[4], k[5], k[6]
    ys, y_new = k[7], k[8]
    t = t0
    h_ctrl = work[W_H]
    if h_ctrl <= 0.0:
        h_ctrl = H_START_S
    err_old = work[W_ERR_OLD] if work[W_ERR_OLD] > 0.0 else 1e-4
    _eval(t, x, v_cmd, knots_t, knots_v, n_knots, p, k1)
    work[W_EVALS] += 1
    while t < t1:
        if not _spend(work):
            break
        t_stop = _next_stop(t, t1, knots_t, n_knots)
        h = min(h_ctrl, H_MAX_S)
        last = False
        if t + h >= t_stop - _time_eps(t_stop):
            h = t_stop - t
            last = True
        for i in range(n):
            ys[i] = x[i] + h * _A21 * k1[i]
        _eval(t + _C2 * h, ys, v_cmd, knots_t, knots_v, n_knots, p, k2)
        for i in range(n):
            ys[i] = x[i] + h * (_A31 * k1[i] + _A32 * k2[i])
        _eval(t + _C3 * h, ys, v_cmd, knots_t, knots_v, n_knots, p, k3)
        for i in range(n):
            ys[i] = x[i] + h * (_A41 * k1[i] + _A42 * k2[i] + _A43 * k3[i])
        _eval(t + _C4 * h, ys, v_cmd, knots_t, knots_v, n_knots, p, k4)
        for i in range(n):
            ys[i] = x[i] + h * (_A51 * k1[i] + _A52 * k2[i] + _A53 * k3[i] + _A54 * k4[i])
        _eval(t + _C5 * h, ys, v_cmd, knots_t, knots_v, n_knots, p, k5)
        for i in range(n):
            ys[i] = x[i] + h * (
                _A61 * k1[i] + _A62 * k2[i] + _A63 * k3[i] + _A64 * k4[i] + _A65 * k5[i]
            )
        t_new = t_stop if last else t + h
        _eval(t_new, ys, v_cmd, knots_t, knots_v, n_knots, p, k6)
        for i in range(n):
            y_new[i] = x[i] + h * (
                _A71 * k1[i] + _A73 * k3[i] + _A74 * k4[i] + _A75 * k5[i] + _A76 * k6[i]
            )
        _eval(t_new, y_new, v_cmd, knots_t, knots_v, n_knots, p, k7)
        work[W_EVALS] += 6
        err = 0.0
        for i in range(n):
            e = h * (
                _E1 * k1[i] + _E3 * k3[i] + _E4 * k4[i] + _E5 * k5[i] + _E6 * k6[i] + _E7 * k7[i]
            )
            scale = atol[i] + rtol * max(abs(x[i]), abs(y_new[i]))
            r = abs(e) / scale
            err = max(err, r)
        fac11 = err**_EXPO1 if err > 0.0 else 0.0
        if err <= 1.0:
            fac = fac11 / err_old**_BETA
            fac = min(1.0 / _FAC_MIN, max(1.0 / _FAC_MAX, fac / _SAFE))
            err_old = max(err, 1e-4)
            for i in range(n):
                x[i] = y_new[i]
                k1[i] = k7[i]
            t = t_new
            work[W_STEPS] += 1
            h_next = h / fac
            # A step cut short by a waveform corner says nothing about the step size to use next.
            h_ctrl = max(h_ctrl, h_next) if last else h_next
        else:
            h_ctrl = h / min(1.0 / _FAC_MIN, fac11 / _SAFE)
            work[W_REJECTS] += 1
            if h_ctrl < 1e-13:
                raise FloatingPointError("integrator step size underflow")
    work[W_H] = h_ctrl
    work[W_ERR_OLD] = err_old
    return t


def new_work() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fresh work vector (no step budget) and scratch for `integrate`."""
    work = np.zeros(WORK_SIZE)
    work[W_BUDGET] = -1.0
    return work, np.zeros((10, STATE_SIZE))


# Exact linear steps: 15.625 us * 2**k, k = 0..6, so that 1 ms ticks are whole steps.
LINEAR_BASE_STEP_S = 1e-3 / 64
LINEAR_LEVELS = 7
TIGHT_LEVELS = 2  # levels short enough for the tight elastic check (under ~1/4 period)


def linear_propagators(
    params: StageParams,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Phi, Gamma (zero-order hold) and A|B rows for the presliding model at each step level."""
    a, b = presliding_model(params)
    phi = np.zeros((LINEAR_LEVELS, STATE_SIZE, STATE_SIZE))
    gamma = np.zeros((LINEAR_LEVELS, STATE_SIZE, 2))
    aug = np.zeros((STATE_SIZE + 2, STATE_SIZE + 2))
    aug[:STATE_SIZE, :STATE_SIZE] = a
    aug[:STATE_SIZE, STATE_SIZE:] = b
    # Shaft and table moved together change no force (the stack's spring sees X - xi): the
    # exact propagator keeps that translation as it is, and so must the rounded one, or a table
    # at rest 250 um out drifts by picometres a second.
    rigid = np.zeros(STATE_SIZE)
    rigid[XI] = rigid[X_TABLE] = 1.0
    e = expm(aug * LINEAR_BASE_STEP_S)
    for level in range(LINEAR_LEVELS):
        phi[level] = e[:STATE_SIZE, :STATE_SIZE]
        phi[level][:, X_TABLE] = rigid - phi[level][:, XI]
        gamma[level] = e[:STATE_SIZE, STATE_SIZE:]
        e = e @ e  # twice the step
    return phi, gamma, np.hstack([a, b])


def expm(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """The matrix exponential: balanced by a diagonal similarity (the state's units differ by
    ten orders of magnitude), then scaling and squaring a Taylor series (m / 2**s of 1-norm
    under 1/4, where 18 terms leave an error below 1e-28 of it). Here rather than
    scipy.linalg.expm, which it matches to 1e-12: importing scipy.linalg took 0.4 s of CPU in
    every control loop process started."""
    d = _balance(m)
    b = m * d[None, :] / d[:, None]  # D^-1 m D
    norm = float(np.abs(b).sum(axis=0).max())
    s = max(0, int(np.ceil(np.log2(norm / 0.25)))) if norm > 0.25 else 0
    x = b / 2.0**s
    term = np.eye(m.shape[0])
    out = term.copy()
    for k in range(1, 19):
        term = term @ x / k
        out += term
    for _ in range(s):
        out = out @ out
    return out * d[:, None] / d[None, :]  # D e^b D^-1


def _balance(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Powers of two d with the rows and columns of D^-1 m D of like norms (Parlett-Reinsch)."""
    a = np.abs(m).copy()
    np.fill_diagonal(a, 0.0)
    d = np.ones(m.shape[0])
    for _ in range(100):
        done = True
        for i in range(m.shape[0]):
            c = float(a[:, i].sum())
            r = float(a[i, :].sum())
            if c == 0.0 or r == 0.0:
                continue
            f = 2.0 ** round(0.5 * np.log2(r / c))
            if f != 1.0:
                done = False
                d[i] *= f
                a[:, i] *= f
                a[i, :] /= f
        if done:
            break
    return d


@njit(cache=True, nogil=True, inline="always")
def _accel(x: NDArray[np.float64], u_vcm: float, u_pzt: float, ab: NDArray[np.float64]) -> float:
    acc = ab[X_DOT, 6] * u_vcm + ab[X_DOT, 7] * u_pzt
    for j in range(STATE_SIZE):
        acc += ab[X_DOT, j] * x[j]
    return acc


@njit(cache=True, nogil=True)
def _try_linear(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    level: int,
    u_vcm: float,
    u_pzt: float,
    phi: NDArray[np.float64],
    gamma: NDArray[np.float64],
    ab: NDArray[np.float64],
    z_limit: float,
    i_limit: float,
) -> bool:
    """y = exact step of x; True if the friction provably stayed elastic during it."""
    h = LINEAR_BASE_STEP_S * 2**level
    for i in range(STATE_SIZE):
        acc = gamma[level, i, 0] * u_vcm + gamma[level, i, 1] * u_pzt
        for j in range(STATE_SIZE):
            acc += phi[level, i, j] * x[j]
        y[i] = acc
    a = max(abs(_accel(x, u_vcm, u_pzt, ab)), abs(_accel(y, u_vcm, u_pzt, ab)))
    if level < TIGHT_LEVELS:
        # While elastic, dz/dt = X_dot: z is monotone unless the velocity changes sign within the
        # step, and then it turns at most |a|max h^2 / 8 beyond the nearer end. Short steps see
        # less than a quarter period of the fastest mode, so |a|max is within 1.5x of the ends.
        excursion = 1.5 * a * h * h / 8.0
    else:
        # Long steps may span many periods of the PZT mode: bound its amplitude by |v| h and
        # |a| h^2 at either end (Taylor for the slow motion).
        v = max(abs(x[X_DOT]), abs(y[X_DOT]))
        excursion = 2.0 * (h * v + h * h * a)
    z_max = max(abs(x[Z_BRISTLE]), abs(y[Z_BRISTLE])) + excursion
    return z_max < z_limit and abs(x[I_COIL]) < i_limit and abs(y[I_COIL]) < i_limit


@njit(cache=True, nogil=True)
def advance(
    x: NDArray[np.float64],
    t0: float,
    t1: float,
    v_cmd: float,
    knots_t: NDArray[np.float64],
    knots_v: NDArray[np.float64],
    n_knots: int,
    p: NDArray[np.float64],
    atol: NDArray[np.float64],
    rtol: float,
    work: NDArray[np.float64],
    k: NDArray[np.float64],
    phi: NDArray[np.float64],
    gamma: NDArray[np.float64],
    ab: NDArray[np.float64],
    stats: NDArray[np.int64],
) -> float:
    """Advance x in place from t0 to t1: exact linear steps where valid, Dormand-Prince elsewhere.

    stats counts [linear steps, linear attempts refused]; `work` and `k` are as for `integrate`.
    Returns the time reached: t1, or earlier if the step budget in `work` ran out.
    """
    linear_ok = p[P_MODEL] == MODEL_ELASTO_PLASTIC
    z_limit = p[P_ZBA] * p[P_FC] / p[P_S0] * (1.0 - 1e-9)
    i_limit = p[P_ILIM]
    v_lim = p[P_VLIM]
    u_vcm = min(max(v_cmd, -v_lim), v_lim)
    y = k[9]
    h0 = LINEAR_BASE_STEP_S
    eps = _time_eps(t1)
    t = t0
    level = LINEAR_LEVELS - 1
    refusals = 0
    while t1 - t > eps:
        if not _spend(work):
            return t
        t_seg = _next_stop(t, t1, knots_t, n_knots)
        u_a = pzt_voltage(t, knots_t, knots_v, n_knots)
        u_b = pzt_voltage(0.5 * (t + t_seg), knots_t, knots_v, n_knots)
        if not linear_ok or u_a != u_b:
            t = integrate(x, t, t_seg, v_cmd, knots_t, knots_v, n_knots, p, atol, rtol, work, k)
            if _spent(work):
                return t
            continue
        while t_seg - t > eps:
            if not _spend(work):
                return t
            rem = t_seg - t
            while level > 0 and h0 * 2**level > rem + eps:
                level -= 1
            h = h0 * 2**level
            if h > rem + eps:
                t = integrate(x, t, t_seg, v_cmd, knots_t, knots_v, n_knots, p, atol, rtol, work, k)
                if _spent(work):
                    return t
            elif _try_linear(x, y, level, u_vcm, u_a, phi, gamma, ab, z_limit, i_limit):
                for i in range(STATE_SIZE):
                    x[i] = y[i]
                t = t_seg if abs(t_seg - (t + h)) <= eps else t + h
                stats[0] += 1
                refusals = 0
                if level < LINEAR_LEVELS - 1:
                    level += 1
            else:
                stats[1] += 1
                if level > 0:
                    level -= 1
                else:
                    # Not elastic now: hand a window to the adaptive stepper, longer each time
                    # the linear step is refused again, so a slide is not chopped into bits.
                    window = min(rem, h * 2**refusals)
                    t_next = t_seg if window >= rem - eps else t + window
                    t = integrate(
                        x, t, t_next, v_cmd, knots_t, knots_v, n_knots, p, atol, rtol, work, k
                    )
                    if _spent(work):
                        return t
                    refusals = min(refusals + 1, 4)
        # The segment ends within eps of its corner: stand on the corner, or the next search for
        # a corner (which skips those within eps) and this loop would disagree for ever.
        t = t_seg
    return t1


@njit(cache=True, nogil=True)
def advance_recorded(
    x: NDArray[np.float64],
    x_before: NDArray[np.float64],
    work_before: NDArray[np.float64],
    budget: float,
    t0: float,
    t1: float,
    v_cmd: float,
    knots_t: NDArray[np.float64],
    knots_v: NDArray[np.float64],
    n_knots: int,
    p: NDArray[np.float64],
    atol: NDArray[np.float64],
    rtol: float,
    work: NDArray[np.float64],
    k: NDArray[np.float64],
    phi: NDArray[np.float64],
    gamma: NDArray[np.float64],
    ab: NDArray[np.float64],
    stats: NDArray[np.int64],
) -> float:
    """`advance` with a step budget, the state and work at entry copied out for a replay."""
    for i in range(x.size):
        x_before[i] = x[i]
    for i in range(work.size):
        work_before[i] = work[i]
    work[W_BUDGET] = budget
    return advance(
        x, t0, t1, v_cmd, knots_t, knots_v, n_knots, p, atol, rtol, work, k, phi, gamma, ab, stats
    )
