"""Set-up of the rig-aware compensation (docs/rig-compensation.md): the discrete models the
compiled step needs, computed once with numpy. No I/O; nothing here runs per sample.

The controller's knowledge of its rig is configuration: the transport delays of
:class:`~plant_emulator.params.RigParams` (whole samples; a fraction of a sample is not modelled)
and the spool and PRV of its nominal :class:`~plant_emulator.params.PlantParams`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from controller import kernels
from controller.linalg import expm
from plant_emulator.params import PlantParams, RigParams


def spool_sample(wn: float, zeta: float, period_s: float) -> NDArray[np.float64]:
    """(A00, A01, A10, A11, B0, B1, M0, M1, M2): the spool xs'' = wn^2 (u - xs) - 2 zeta wn xs'
    over one sample with u held, and the mean of xs over it (exact, matrix exponential)."""
    m = np.zeros((4, 4))  # state (xs, vs, u, integral of xs)
    m[0, 1] = 1.0
    m[1, 0], m[1, 1], m[1, 2] = -wn * wn, -2.0 * zeta * wn, wn * wn
    m[3, 0] = 1.0
    e = expm(m * period_s)
    return np.array(
        [e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2],
         e[3, 0] / period_s, e[3, 1] / period_s, e[3, 2] / period_s]
    )  # fmt: skip


def fill_compensation(
    c: NDArray[np.float64],
    model: PlantParams,
    rig: RigParams,
    period_s: float,
    enabled: bool,
) -> None:
    """The compensation's entries of a controller settings array (zeros when off)."""
    c[kernels.C_COMP : kernels.N_C] = 0.0
    if not enabled:
        return
    for name in ("u1_delay_samples", "u2_delay_samples"):
        if getattr(rig, name) > kernels.HISTORY - 2:
            raise ValueError(f"compensation handles delays up to {kernels.HISTORY - 2} samples")
    c[kernels.C_COMP] = 1.0
    c[kernels.C_PRED] = 1.0
    c[kernels.C_D1] = rig.u1_delay_samples
    c[kernels.C_D2] = rig.u2_delay_samples
    if model.spool_bandwidth_hz > 0.0:
        wn = 2.0 * math.pi * model.spool_bandwidth_hz
        c[kernels.C_SPOOL] = 1.0
        c[kernels.C_SP : kernels.C_SP + 9] = spool_sample(wn, model.spool_damping, period_s)
    tau = model.prv_time_constant_s
    if tau > 0.0:
        a = math.exp(-period_s / tau)
        c[kernels.C_PRV_A] = a
        c[kernels.C_PRV_M] = tau / period_s * (1.0 - a)
    c[kernels.C_ANTICIP] = rig.u2_delay_samples * period_s + tau


def open_loop_matrices(
    f: NDArray[np.float64], period_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(Phi, G_f) of z' = F z + e3 f over one sample, f held: the observer's model without its
    innovation, for the prediction across the delay."""
    n = f.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = f
    m[2, n] = 1.0
    e = expm(m * period_s)
    return e[:n, :n], e[:n, n]
