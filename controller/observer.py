"""Extended state observer (paper eq 21) with the nonlinear disturbance observer (eqs 22-25).

State z = (x1, x2, x3, x4, d1): position, velocity, x3 = A1 pL/m, the extended state x4 (lumped
d2) and the NDO's d1 estimate. Without the NDO (OFC, SMC) d1 is identically zero.

The NDO as the paper writes it, d1 = zeta + x2/lambda with
zeta' = -(zeta + x2/lambda)/lambda + ((b/m) x2 - x3)/lambda, is, after substituting the ESO's
x2 equation, exactly d1' = (a2/eps^2)/lambda * (y - x1): an integral of the innovation. d1 and
x3 enter the x2 equation only as their sum, so the pair (x3, d1) has an exact zero eigenvalue: the
sum x3 + d1 is estimated, the split is not (paper Fig 9 notwithstanding). The reports show this.

Discretisation
--------------
The paper's observer is continuous. Forward Euler at the controller period T is unstable below
~915 Hz (ESO) and ~2144 Hz (ESO+NDO). The default here is an *exact* discretisation of the
linear part: the ESO's gains, the integrator chain, phi1 = -(b/m) x2, the d1 coupling and the
nominal hydraulic stiffness -g2(0) x2 enter the matrix F and are propagated with exp(F T); the
measurement is interpolated linearly between samples (first-order hold, so z_k already uses y_k);
the remaining nonlinear terms, g1 u1 and phi2 - (-g2(0) x2), are held over the sample (they are
smooth and slow against T). Every mode of the linear part then maps to |exp(lambda T)| < 1 at any
rate, except the structural zero mode of (x3, d1), which stays at exactly 1 as in continuous time.
:func:`spectral_radii` gives the figures used in the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.linalg import expm, spectral_radius
from controller.model_terms import g1_gains, g2_g3, phi2
from plant_emulator.errors import ParameterError
from plant_emulator.params import PlantParams

DISCRETISATIONS = ("exact", "euler")


@dataclass(frozen=True)
class ObserverParams:
    """ESO bandwidth parameterisation and NDO gain (paper Section 6)."""

    epsilon: float = 0.01
    alpha: tuple[float, float, float, float] = (40.0, 600.0, 4000.0, 10000.0)
    ndo_lambda_s: float = 0.002
    use_ndo: bool = True
    discretisation: str = "exact"

    def __post_init__(self) -> None:
        values = (self.epsilon, self.ndo_lambda_s, *self.alpha)
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            raise ParameterError(
                f"observer epsilon, lambda and alpha must be finite and > 0: {self}"
            )
        if self.discretisation not in DISCRETISATIONS:
            raise ParameterError(
                f"unknown discretisation {self.discretisation!r}; choose one of {DISCRETISATIONS}"
            )

    @property
    def gains(self) -> tuple[float, float, float, float]:
        """L_i = alpha_i / eps^i."""
        e = self.epsilon
        a = self.alpha
        return (a[0] / e, a[1] / e**2, a[2] / e**3, a[3] / e**4)


def linear_part(
    model: PlantParams, params: ObserverParams, g2_in_matrix: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(F, Ly): z' = F z + Ly y + e3 f for the observer's linear part."""
    l1, l2, l3, l4 = params.gains
    n = 5 if params.use_ndo else 4
    f = np.zeros((n, n))
    ly = np.zeros(n)
    f[0, 0], f[0, 1], ly[0] = -l1, 1.0, l1
    f[1, 0], f[1, 1], f[1, 2], ly[1] = -l2, -model.damping_nspm / model.mass_kg, 1.0, l2
    f[2, 0], f[2, 1], f[2, 3], ly[2] = -l3, -g2_in_matrix, 1.0, l3
    f[3, 0], ly[3] = -l4, l4
    if params.use_ndo:
        f[1, 4] = 1.0
        f[4, 0], ly[4] = -l2 / params.ndo_lambda_s, l2 / params.ndo_lambda_s
    return f, ly


def discrete_matrices(
    f: NDArray[np.float64], ly: NDArray[np.float64], period_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Exact discretisation with first-order hold on y and zero-order hold on f.

    Returns (Phi, G_y, G_slope, G_f) with
    z_{k+1} = Phi z_k + G_y y_k + G_slope (y_{k+1} - y_k) + G_f f_k.
    """
    n = f.shape[0]
    m = np.zeros((n + 3, n + 3))
    m[:n, :n] = f
    m[:n, n] = ly  # y(t) = y_k + s * slope
    m[n, n + 1] = 1.0  # dy/ds = slope
    m[2, n + 2] = 1.0  # f enters the x3 row
    big = expm(m * period_s)
    phi = big[:n, :n]
    return phi, big[:n, n], big[:n, n + 1] / period_s, big[:n, n + 2]


class ExtendedStateObserver:
    """ESO (+ NDO) stepped once per sample with the measured position.

    ``update(y, u1, ps)`` advances the estimate from the previous sample to this one, with the
    u1 and ps that were applied in between.
    """

    def __init__(self, model: PlantParams, params: ObserverParams, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ParameterError(f"observer period must be finite and > 0, got {period_s!r}")
        self.model = model
        self.params = params
        self.period_s = period_s
        self.n = 5 if params.use_ndo else 4
        self._gains = params.gains
        self._lambda = params.ndo_lambda_s
        self._b_m = model.damping_nspm / model.mass_kg
        self._g2_nominal = g2_g3(model, 0.0)[0] if params.discretisation == "exact" else 0.0
        f, ly = linear_part(model, params, self._g2_nominal)
        if params.discretisation == "exact":
            phi, gy, gs, gf = discrete_matrices(f, ly, period_s)
        else:  # forward Euler, for comparison with the paper's continuous design
            phi = np.eye(self.n) + period_s * f
            gy, gs, gf = period_s * ly, np.zeros(self.n), np.zeros(self.n)
            gf[2] = period_s
        self._phi = tuple(tuple(float(v) for v in row) for row in phi)
        self._gy = tuple(float(v) for v in gy)
        self._gs = tuple(float(v) for v in gs)
        self._gf = tuple(float(v) for v in gf)
        self._rows = tuple(zip(self._phi, self._gy, self._gs, self._gf, strict=True))
        self.z: list[float] = [0.0] * self.n
        self._y_prev = 0.0

    def reset(self, y0_m: float) -> None:
        """Start at rest at the measured position."""
        self.z = [0.0] * self.n
        self.z[0] = y0_m
        self._y_prev = y0_m

    @property
    def d1(self) -> float:
        return self.z[4] if self.n == 5 else 0.0

    def held_input(self, u1_v: float, ps_pa: float) -> float:
        """The nonlinear x3-row terms held over a sample: g1 u1 + phi2 + g2_nominal x2."""
        z = self.z
        g1_pos, g1_neg = g1_gains(self.model, z[0], z[2], ps_pa)
        g1u = (g1_pos if u1_v >= 0.0 else g1_neg) * u1_v
        return g1u + phi2(self.model, z[0], z[1], z[2], ps_pa) + self._g2_nominal * z[1]

    def update(self, y_m: float, u1_v: float, ps_pa: float) -> None:
        """Advance one sample: from the previous measurement to ``y_m``."""
        f_held = self.held_input(u1_v, ps_pa)
        y0 = self._y_prev
        dy = y_m - y0
        z = self.z
        # unrolled z' = Phi z + G_y y0 + G_s dy + G_f f: this runs once per sample in real time
        if self.n == 5:
            z0, z1, z2, z3, z4 = z
            self.z = [
                r[0] * z0
                + r[1] * z1
                + r[2] * z2
                + r[3] * z3
                + r[4] * z4
                + a * y0
                + b * dy
                + c * f_held
                for r, a, b, c in self._rows
            ]
        else:
            z0, z1, z2, z3 = z
            self.z = [
                r[0] * z0 + r[1] * z1 + r[2] * z2 + r[3] * z3 + a * y0 + b * dy + c * f_held
                for r, a, b, c in self._rows
            ]
        self._y_prev = y_m

    def x2_rate(self, y_m: float) -> float:
        """Continuous-time x2_hat' (ESO RHS, innovation included), for beta2c'."""
        z = self.z
        return z[2] - self._b_m * z[1] + self.d1 + self._gains[1] * (y_m - z[0])

    def d1_rate(self, y_m: float) -> float:
        """Continuous-time d1_hat' = zeta' + x2_hat'/lambda = (a2/eps^2)/lambda * (y - x1)."""
        if self.n == 4:
            return 0.0
        return self._gains[1] / self._lambda * (y_m - self.z[0])


def spectral_radii(
    model: PlantParams, params: ObserverParams, rate_hz: float, positions_m: tuple[float, ...]
) -> dict[str, float]:
    """Spectral radius of the linearised discrete observer at ``rate_hz``.

    The explicitly held part of the hydraulic stiffness, -(g2(y) - g2_matrix) x2, is included as
    feedback, for each position in ``positions_m``; the worst case is reported. ``structural`` is
    the modulus of the eigenvalue that belongs to the unobservable (x3, d1) direction (1.0 with the
    NDO), ``others`` the largest of the rest: the figure that decides stability with margin.
    """
    period = 1.0 / rate_hz
    exact = params.discretisation == "exact"
    g2_matrix = g2_g3(model, 0.0)[0] if exact else 0.0
    f, ly = linear_part(model, params, g2_matrix)
    if exact:
        phi, _, _, gf = discrete_matrices(f, ly, period)
    else:
        phi = np.eye(f.shape[0]) + period * f
        gf = np.zeros(f.shape[0])
        gf[2] = period
    worst_all = 0.0
    worst_other = 0.0
    structural = 0.0
    for y in positions_m:
        g2 = g2_g3(model, y)[0]
        row = np.zeros(f.shape[0])
        row[1] = -(g2 - g2_matrix)
        closed = phi + np.outer(gf, row)
        eig = np.linalg.eigvals(closed)
        mods = np.sort(np.abs(eig))[::-1]
        worst_all = max(worst_all, spectral_radius(closed))
        if params.use_ndo:
            # the structural mode is the eigenvalue closest to 1 on the real axis
            idx = int(np.argmin(np.abs(eig - 1.0)))
            structural = max(structural, float(abs(eig[idx])))
            others = np.delete(np.abs(eig), idx)
            worst_other = max(worst_other, float(np.max(others)))
        else:
            worst_other = max(worst_other, float(mods[0]))
    return {"all": worst_all, "others": worst_other, "structural": structural}
