"""Identification of the VCM's parameters by recursive least squares (paper Sec. VI.A, Table 1).

The bench of the paper: the shaft disconnected from the table, the coil driven by a voltage, the
shaft position and the coil current recorded, and the two equations of the VCM (paper eq. 2-3)

    electrical:  V = R I + L dI/dt + K_m xi_dot
    mechanical:  m xi_ddot = K_v I - c xi_dot

fitted by recursive least squares. The device is `sim.vcm_alone.VcmAlone`, with the stage's
DAC, current monitor (5 mA steps plus noise) and a 10 nm position sensor (plus noise).

Scale. From V, I and xi alone the mechanical equation fixes only K_v/m and c/m; the electrical
equation fixes R, L and K_m. As the paper does (Table 1 lists K_v = K_m = 4.029), the force and
back-EMF constants are taken to be one constant in SI units (N/A = V s/m, which holds for an
ideal, lossless VCM by energy conservation): K_v = K_m, hence m = K_m / (K_v/m) and
c = (c/m) m. A plant whose K_v differs from its K_m shows that difference as an error in K_v, m
and c.

Excitation. One sine leaves the electrical equation unidentifiable in steady state (three
unknowns, two equations: amplitude and phase), so the coil gets a multisine spanning the
mechanical pole (c/m, 4.5 Hz), the electrical pole (R/L, 6.2 Hz) and the band above, where dI/dt
separates from the back-EMF; amplitudes keep the free shaft within about 5 mm and the voltage
within the amplifier's 10 V. The sample rate is the paper's VCM loop, 1 kHz.

Regression. The equations are not differentiated numerically but integrated over the sample
intervals, where the held voltage makes them exact; what remains approximate is quadrature of the
sampled current and position. The quadratures are fourth order and account for the kink that
each voltage step puts in dI/dt (dI/dt jumps by (V_k - V_{k-1})/L): that adds one regressor per
equation, whose coefficient (R/L, K_v/(m L)) is not used. Without noise the fit recovers the
parameters to about 1e-5. The current noise, through the dI/dt regressor, would bias the fit
(errors in variables); every row (left side and regressors alike) therefore passes through the
same low-pass filter, which keeps the equations exact and removes the noise above the excitation.

Pure: numbers in, numbers out. `identify` runs the simulated bench; `estimate_vcm_parameters` is
the estimator alone, for records from a real bench.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

PARAMETER_KEYS = (
    "shaft_mass_kg",
    "vcm_damping_ns_per_m",
    "coil_inductance_h",
    "coil_resistance_ohm",
    "force_constant_n_per_a",
    "back_emf_constant_vs_per_m",
)

BENCH_CURRENT_NOISE_A = 2e-3
DEFAULT_DURATION_S = 20.0
DEFAULT_DT_S = 1e-3
DEFAULT_CUTOFF_HZ = 30.0
FILTER_ORDER = 2
_MARGIN = 2  # rows need samples k-2 .. k+2


class IdentificationError(RuntimeError):
    """The bench run is unusable (shaft out of the sensor's range, current limit reached)."""


@dataclass(frozen=True, slots=True)
class Multisine:
    """The excitation voltage: a sum of sines with Schroeder phases (low crest factor), faded in
    over `ramp_s` by a raised cosine so the free shaft starts without a jerk or a large drift."""

    frequencies_hz: tuple[float, ...] = (2.0, 4.0, 7.0, 12.0, 20.0, 35.0, 60.0)
    amplitudes_v: tuple[float, ...] = (0.08, 0.15, 0.3, 0.8, 2.0, 2.5, 2.0)
    ramp_s: float = 1.0

    def __post_init__(self) -> None:
        if len(self.frequencies_hz) != len(self.amplitudes_v) or not self.frequencies_hz:
            raise ValueError("frequencies_hz and amplitudes_v must be non-empty and equally long")
        if not all(math.isfinite(f) and f > 0.0 for f in self.frequencies_hz):
            raise ValueError(f"frequencies_hz must be finite and > 0, got {self.frequencies_hz}")
        if not all(math.isfinite(a) and a >= 0.0 for a in self.amplitudes_v):
            raise ValueError(f"amplitudes_v must be finite and >= 0, got {self.amplitudes_v}")
        if not (math.isfinite(self.ramp_s) and self.ramp_s >= 0.0):
            raise ValueError(f"ramp_s must be finite and >= 0, got {self.ramp_s}")

    @property
    def phases_rad(self) -> NDArray[np.float64]:
        n = len(self.frequencies_hz)
        k = np.arange(1, n + 1, dtype=np.float64)
        return -np.pi * k * (k - 1.0) / n

    def voltage_v(self, time_s: ArrayLike) -> NDArray[np.float64]:
        t = np.asarray(time_s, dtype=np.float64)
        v = np.zeros_like(t)
        for f, a, ph in zip(self.frequencies_hz, self.amplitudes_v, self.phases_rad, strict=True):
            v += a * np.sin(2.0 * np.pi * f * t + ph)
        if self.ramp_s > 0.0:
            fade = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / self.ramp_s, 0.0, 1.0))
            v *= fade
        return v


class RecursiveLeastSquares:
    """Recursive least squares for y = phi . theta, with an optional forgetting factor.

    Starts from theta0 (zeros) with covariance `initial_covariance` times the identity: a weak
    prior that the data overrule after a few rows. With forgetting = 1 the estimate after n rows
    equals batch least squares on those rows (up to that prior).
    """

    def __init__(
        self,
        n_parameters: int,
        *,
        initial_covariance: float = 1e6,
        forgetting: float = 1.0,
        theta0: ArrayLike | None = None,
    ) -> None:
        if n_parameters < 1:
            raise ValueError(f"n_parameters must be >= 1, got {n_parameters}")
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must lie in (0, 1], got {forgetting}")
        if not initial_covariance > 0.0:
            raise ValueError(f"initial_covariance must be > 0, got {initial_covariance}")
        self.forgetting = forgetting
        self._theta = (
            np.zeros(n_parameters)
            if theta0 is None
            else np.array(theta0, dtype=np.float64).reshape(n_parameters)
        )
        self._p = np.eye(n_parameters) * initial_covariance
        self.rows = 0

    @property
    def theta(self) -> NDArray[np.float64]:
        return self._theta.copy()

    @property
    def covariance(self) -> NDArray[np.float64]:
        return self._p.copy()

    def update(self, phi: ArrayLike, y: float) -> NDArray[np.float64]:
        """Take one row; returns the new estimate."""
        phi_v = np.asarray(phi, dtype=np.float64)
        p_phi = self._p @ phi_v
        gain = p_phi / (self.forgetting + phi_v @ p_phi)
        self._theta = self._theta + gain * (float(y) - phi_v @ self._theta)
        p = (self._p - np.outer(gain, p_phi)) / self.forgetting
        self._p = 0.5 * (p + p.T)
        self.rows += 1
        return self._theta

    def fit(self, phi: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Take the rows in order; returns the estimate after each row, shape (rows, n)."""
        rows = np.asarray(phi, dtype=np.float64)
        target = np.asarray(y, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self._theta.size or target.shape != rows.shape[:1]:
            raise ValueError(
                f"phi must be (rows, {self._theta.size}) and y (rows,), "
                f"got {rows.shape} and {target.shape}"
            )
        history = np.empty_like(rows)
        for k in range(rows.shape[0]):
            history[k] = self.update(rows[k], target[k])
        return history


def electrical_regression(
    voltage_v: NDArray[np.float64],
    position_m: NDArray[np.float64],
    current_a: NDArray[np.float64],
    dt_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rows (phi, y) of V = R I + L dI/dt + K_m xi_dot over each interval [t_k, t_k+1].

    Exactly, T V_k = L (I_k+1 - I_k) + R (integral of I) + K_m (xi_k+1 - xi_k). The integral is
    the four-point rule plus the correction for the kinks of I at t_k and t_k+1. Divided by T:
    y = V_k, phi = (dI/dt, I_mean, xi_dot, kink) for theta = (L, R, K_m, R/L);
    rows for k = 2 .. N-3.
    """
    v, x, i, t = voltage_v, position_m, current_a, dt_s
    k = np.arange(_MARGIN, v.size - _MARGIN)
    i_mean = (-i[k - 1] + 13.0 * i[k] + 13.0 * i[k + 1] - i[k + 2]) / 24.0
    kink = t / 24.0 * (v[k + 1] - v[k - 1])
    phi = np.column_stack([(i[k + 1] - i[k]) / t, i_mean, (x[k + 1] - x[k]) / t, kink])
    return phi, v[k].copy()


def mechanical_regression(
    voltage_v: NDArray[np.float64],
    position_m: NDArray[np.float64],
    current_a: NDArray[np.float64],
    dt_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rows (phi, y) of xi_ddot = (K_v/m) I - (c/m) xi_dot over each pair of intervals.

    Exactly, xi_k+1 - 2 xi_k + xi_k-1 is the tent-weighted integral of xi_ddot over
    [t_k-1, t_k+1]. The current's tent integral is the (1, 10, 1)/12 rule plus the correction for
    its kink at t_k; the position's is a five-point difference. Divided by T^2:
    y = second difference, phi = (I_tent, kink, -xi_dot) for theta = (K_v/m, K_v/(m L), c/m);
    rows for k = 2 .. N-3.
    """
    v, x, i, t = voltage_v, position_m, current_a, dt_s
    k = np.arange(_MARGIN, v.size - _MARGIN)
    i_tent = (i[k - 1] + 10.0 * i[k] + i[k + 1]) / 12.0
    kink = t / 12.0 * (v[k] - v[k - 1])
    velocity = (7.0 / 12.0 * (x[k + 1] - x[k - 1]) - (x[k + 2] - x[k - 2]) / 24.0) / t
    y = (x[k + 1] - 2.0 * x[k] + x[k - 1]) / (t * t)
    return np.column_stack([i_tent, kink, -velocity]), y


def _lowpass(rows: NDArray[np.float64], cutoff_hz: float, dt_s: float) -> NDArray[np.float64]:
    """The same causal Butterworth low-pass on every column (zero initial state)."""
    b, a = scipy.signal.butter(FILTER_ORDER, cutoff_hz, fs=1.0 / dt_s)
    return np.asarray(scipy.signal.lfilter(b, a, rows, axis=0))


def _fit_normalized(phi: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """RLS history in the original units; columns and target are scaled to unit RMS first (for
    the conditioning of the covariance update only: the estimate is unchanged by it)."""
    col_scale = np.sqrt(np.mean(phi * phi, axis=0))
    col_scale[col_scale == 0.0] = 1.0
    y_scale = float(np.sqrt(np.mean(y * y))) or 1.0
    rls = RecursiveLeastSquares(phi.shape[1])
    history = rls.fit(phi / col_scale, y / y_scale)
    return history * (y_scale / col_scale)


@dataclass(frozen=True, slots=True)
class VcmEstimate:
    """The identified parameters (TOML keys), and how the estimates evolved with the data."""

    parameters: dict[str, float]
    time_s: NDArray[np.float64] = field(repr=False)
    history: dict[str, NDArray[np.float64]] = field(repr=False)


def estimate_vcm_parameters(
    voltage_v: ArrayLike,
    position_m: ArrayLike,
    current_a: ArrayLike,
    dt_s: float,
    *,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> VcmEstimate:
    """Fit the VCM's equations to a record: voltage_v[k] held over [t_k, t_k+1], position_m[k]
    and current_a[k] read at t_k = k dt_s, starting from rest.

    `history[key][j]` is the estimate once row j (which needs the samples up to j + 3) is in;
    `time_s[j]` is the time of that last sample.
    """
    v = np.asarray(voltage_v, dtype=np.float64).ravel()
    x = np.asarray(position_m, dtype=np.float64).ravel()
    i = np.asarray(current_a, dtype=np.float64).ravel()
    if not v.size == x.size == i.size:
        raise ValueError(f"the record's arrays differ in length: {v.size}, {x.size}, {i.size}")
    if v.size < 2 * _MARGIN + 8:
        raise ValueError(f"the record is too short: {v.size} samples")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.5 / dt_s):
        raise ValueError(
            f"cutoff_hz must lie between 0 and the Nyquist frequency "
            f"{0.5 / dt_s:g} Hz, got {cutoff_hz!r}"
        )
    if not (np.isfinite(v).all() and np.isfinite(x).all() and np.isfinite(i).all()):
        raise ValueError("the record contains NaN or infinite samples")

    phi_e, y_e = electrical_regression(v, x, i, dt_s)
    phi_m, y_m = mechanical_regression(v, x, i, dt_s)
    rows_e = _lowpass(np.column_stack([phi_e, y_e]), cutoff_hz, dt_s)
    rows_m = _lowpass(np.column_stack([phi_m, y_m]), cutoff_hz, dt_s)
    theta_e = _fit_normalized(rows_e[:, :-1], rows_e[:, -1])
    theta_m = _fit_normalized(rows_m[:, :-1], rows_m[:, -1])

    inductance, resistance, back_emf = theta_e[:, 0], theta_e[:, 1], theta_e[:, 2]
    force_constant = back_emf  # K_v = K_m: the scale the mechanical equation lacks
    with np.errstate(divide="ignore", invalid="ignore"):
        mass = force_constant / theta_m[:, 0]
    damping = theta_m[:, 2] * mass
    history = {
        "shaft_mass_kg": mass,
        "vcm_damping_ns_per_m": damping,
        "coil_inductance_h": inductance,
        "coil_resistance_ohm": resistance,
        "force_constant_n_per_a": force_constant.copy(),
        "back_emf_constant_vs_per_m": back_emf,
    }
    time_s = (np.arange(_MARGIN, v.size - _MARGIN, dtype=np.float64) + _MARGIN) * dt_s
    parameters = {key: float(history[key][-1]) for key in PARAMETER_KEYS}
    return VcmEstimate(parameters, time_s, history)
