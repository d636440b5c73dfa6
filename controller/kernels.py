"""The per-sample control step, compiled (numba): observers, the five laws, the supply law.

This module is the one implementation of the estimation and control equations (the paper's
eqs 12-17 and 21-46, Table 2, and the project's SMC design); :mod:`controller.controllers`,
:mod:`controller.observer` and :mod:`controller.supply_pressure` are typed Python APIs over it.
Everything is a pure function of arrays built once at set-up:

* ``p``: the controller's *nominal* plant model, :func:`plant_emulator.hydraulics.params_array`;
* ``c``: gains and settings, index constants ``C_*`` (:func:`controller.controllers` builds it);
* ``o``: the observer's discrete matrices, shape (5, 8): row i is (Phi[i, 0:5], G_y[i],
  G_slope[i], G_f[i]) (zeros for PID; the d1 row and column are zero without the NDO);
* ``s``: the controller's state, index constants ``S_*``, updated in place.

With ``NUMBA_DISABLE_JIT=1`` the same source runs as plain Python. No I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from controller.trajectory import reference_kernel
from plant_emulator.hydraulics import (
    A1,
    A2,
    BE,
    CT,
    DAMP,
    KRV,
    KT,
    MASS,
    PR,
    U1_LIM,
    g_functions,
    supply_command_pa,
    u2_for_pressure_v,
)

Array = NDArray[np.float64]

# controller kinds (the registry in controller.controllers maps names to these)
PID = 0
SMC = 1
OFC = 2
OFDC = 3
OFDESC = 4

# --------------------------------------------------------------------------- settings layout
C_KIND = 0
C_PERIOD = 1  # s
C_USE_NDO = 2  # 0/1
C_VARIABLE_PRESSURE = 3  # 0/1
C_KP = 4  # PID, V/m
C_KI = 5  # V/(m s)
C_KD = 6  # V s/m
C_SMC_K1 = 7  # m/s^3
C_SMC_C1 = 8  # 1/s^2
C_SMC_C2 = 9  # 1/s
C_SMC_PHI = 10  # boundary layer, m/s^2
C_BS_K1 = 11  # backstepping gains
C_BS_K2 = 12
C_BS_K3 = 13
C_L1 = 14  # ESO gains alpha_i / eps^i
C_L2 = 15
C_L3 = 16
C_L4 = 17
C_LAMBDA = 18  # NDO lambda, s
C_B_M = 19  # b/m of the nominal model
C_G2_NOMINAL = 20  # g2(0) inside the observer's matrix (0 for the Euler discretisation)
C_FIXED_PS = 21  # Pa
C_U1_NOMINAL = 22  # supply law's nominal opening, V
C_MARGIN = 23  # supply law's margin, Pa
C_USE_LOAD = 24  # 0/1: d1_hat in the supply law
C_MAX_RATE = 25  # PRV command rate limit, Pa/s
# rig-aware compensation (docs/rig-compensation.md); all zero: the paper's design
C_COMP = 26  # 0/1
C_D1 = 27  # u1 transport delay, whole samples
C_D2 = 28  # u2 transport delay, whole samples
C_SPOOL = 29  # 0/1: the controller models the PDV spool
C_SP = 30  # 30..38: spool over one sample: xs1 = A00 xs + A01 vs + B0 u, vs1 = A10 xs + A11 vs
#            + B1 u, mean opening = M0 xs + M1 vs + M2 u (A00 A01 A10 A11 B0 B1 M0 M1 M2)
C_PRV_A = 39  # PRV lag over one sample: exp(-T/tau) (0: static PRV)
C_PRV_M = 40  # the lag's mean over a sample: ps_cmd + (ps0 - ps_cmd) * C_PRV_M
C_ANTICIP = 41  # s: the supply law looks this far ahead (u2 delay + PRV lag)
C_PRED = 42  # 0/1: the law at the state predicted to when the command acts (else: now)
N_C = 43

# --------------------------------------------------------------------------- state layout
S_Z = 0  # z = (x1, x2, x3, x4, d1) at 0..4
S_Y_PREV = 5  # measurement of the previous sample (first-order hold)
S_U1 = 6  # last command, V
S_U2 = 7
S_PS = 8  # supply pressure the controller believes in force, Pa
S_ERROR = 9  # y - yd at the last step, m
S_STARTED = 10  # 0/1
S_INTEGRAL = 11  # PID error integral, m s
S_E_PREV = 12  # PID previous error, m
S_YD = 13  # the reference position of the last step, m
HISTORY = 16  # commands kept (the longest delay the compensation handles is HISTORY - 2)
S_HIST = 14  # 14..45: ring of the last commands (u1, u2)
S_NCMD = 46  # commands issued since the start
S_XS = 47  # the controller's model of the spool: position (V) ...
S_VS = 48  # ... and velocity (V/s)
S_PSM = 49  # its model of the lagged PRV's pressure, Pa
N_S = 50

#: Floor on the orifice pressure drop inside g1 (Pa). g1 -> 0 when the estimated load pressure
#: approaches the supply, and u1 = (...)/g1 would blow up; the floor bounds the model gain's
#: inverse (u1 saturates anyway).
G1_DROP_FLOOR_PA = 0.5e5


# --------------------------------------------------------------------------- model terms (eq 11)


@njit(cache=True, error_model="numpy")
def g1_gains(p: Array, y_m: float, x3_mps2: float, ps_pa: float) -> tuple[float, float]:
    """(g1 for u1 >= 0, g1 for u1 < 0), paper eq 11, with the drop floored at 0.5 bar."""
    n = p[A2] / p[A1]
    p_load = p[MASS] * x3_mps2 / p[A1]
    common = p[KT] * p[BE] / p[MASS] * g_functions(p, y_m)[0]
    drop_fwd = max((ps_pa - p_load) / (1.0 + n), G1_DROP_FLOOR_PA)
    drop_bwd = max((n * ps_pa + p_load) / (1.0 + n), G1_DROP_FLOOR_PA)
    return common * math.sqrt(drop_fwd), common * math.sqrt(drop_bwd)


@njit(cache=True, error_model="numpy")
def g2_g3(p: Array, y_m: float) -> tuple[float, float]:
    """(g2, g3) of eq 11."""
    ga, gb = g_functions(p, y_m)
    return p[BE] / p[MASS] * gb, p[BE] * p[CT] / p[MASS] * ga


@njit(cache=True, error_model="numpy")
def phi2(p: Array, y_m: float, x2_mps: float, x3_mps2: float, ps_pa: float) -> float:
    """phi2 = -g2 x2 - 2 m g3 x3/((1+n) A1) - (n-1) ps g3/(1+n) (the paper's /A1 typo removed)."""
    g2, g3 = g2_g3(p, y_m)
    n = p[A2] / p[A1]
    return (
        -g2 * x2_mps
        - 2.0 * p[MASS] * g3 * x3_mps2 / ((1.0 + n) * p[A1])
        - (n - 1.0) * ps_pa * g3 / (1.0 + n)
    )


@njit(cache=True, error_model="numpy")
def lumped_disturbance(
    p: Array, y: float, v: float, x3: float, x3_rate: float, u1: float, ps: float
) -> float:
    """x3' minus the model's g1 u1 + phi2 at a (true) state: what the ESO's x4 estimates."""
    g1p, g1n = g1_gains(p, y, x3, ps)
    return x3_rate - (g1p if u1 >= 0.0 else g1n) * u1 - phi2(p, y, v, x3, ps)


# --------------------------------------------------------------------------- supply law (12-17)


@njit(cache=True, error_model="numpy")
def variable_supply_pressure(
    p: Array,
    nominal_u1_v: float,
    margin_pa: float,
    use_load_estimate: bool,
    yd1_mps: float,
    yd2_mps2: float,
    d1_mps2: float,
) -> float:
    """Desired supply pressure psd (Pa), eqs 16 (forward, yd' >= 0) and 17 (backward)."""
    a1 = p[A1]
    a2 = p[A2]
    m = p[MASS]
    b = p[DAMP]
    pr = p[PR]
    if not use_load_estimate:
        d1_mps2 = 0.0
    kt = p[KT]
    q = yd1_mps * yd1_mps / (kt * kt * (nominal_u1_v * nominal_u1_v))
    if yd1_mps >= 0.0:
        p2d = a2 * a2 * q + pr
        p1d = (p2d * a2 + m * yd2_mps2 + b * yd1_mps - m * d1_mps2) / a1
        return p1d + a1 * a1 * q + margin_pa
    p1d = a1 * a1 * q + pr
    p2d = (p1d * a1 - m * yd2_mps2 - b * yd1_mps + m * d1_mps2) / a2
    return p2d + a2 * a2 * q + margin_pa


# --------------------------------------------------------------------------- observer (21-25)


@njit(cache=True, error_model="numpy")
def observer_reset(s: Array, y0_m: float) -> None:
    """Start at rest at the measured position."""
    for i in range(5):
        s[S_Z + i] = 0.0
    s[S_Z] = y0_m
    s[S_Y_PREV] = y0_m


@njit(cache=True, error_model="numpy")
def held_input(p: Array, c: Array, s: Array, u1_v: float, ps_pa: float) -> float:
    """The nonlinear x3-row terms held over a sample: g1 u1 + phi2 + g2_nominal x2."""
    z0 = s[S_Z]
    z1 = s[S_Z + 1]
    z2 = s[S_Z + 2]
    g1_pos, g1_neg = g1_gains(p, z0, z2, ps_pa)
    g1u = (g1_pos if u1_v >= 0.0 else g1_neg) * u1_v
    return g1u + phi2(p, z0, z1, z2, ps_pa) + c[C_G2_NOMINAL] * z1


@njit(cache=True, error_model="numpy")
def observer_update(
    p: Array, c: Array, o: Array, s: Array, y_m: float, u1_v: float, ps_pa: float
) -> None:
    """Advance one sample: z' = Phi z + G_y y0 + G_s (y - y0) + G_f f, from the previous
    measurement y0 to ``y_m``, with the u1 and ps applied in between."""
    f_held = held_input(p, c, s, u1_v, ps_pa)
    y0 = s[S_Y_PREV]
    dy = y_m - y0
    z0 = s[S_Z]
    z1 = s[S_Z + 1]
    z2 = s[S_Z + 2]
    z3 = s[S_Z + 3]
    z4 = s[S_Z + 4]
    for i in range(5):
        r = o[i]
        s[S_Z + i] = (
            r[0] * z0
            + r[1] * z1
            + r[2] * z2
            + r[3] * z3
            + r[4] * z4
            + r[5] * y0
            + r[6] * dy
            + r[7] * f_held
        )
    s[S_Y_PREV] = y_m


@njit(cache=True, error_model="numpy")
def x2_rate(c: Array, s: Array, y_m: float) -> float:
    """Continuous-time x2_hat' (ESO RHS, innovation included), for beta2c'."""
    return s[S_Z + 2] - c[C_B_M] * s[S_Z + 1] + s[S_Z + 4] + c[C_L2] * (y_m - s[S_Z])


@njit(cache=True, error_model="numpy")
def d1_rate(c: Array, s: Array, y_m: float) -> float:
    """Continuous-time d1_hat' = zeta' + x2_hat'/lambda = (a2/eps^2)/lambda * (y - x1)."""
    if c[C_USE_NDO] == 0.0:
        return 0.0
    return c[C_L2] / c[C_LAMBDA] * (y_m - s[S_Z])


# --------------------------------------------------------------------------- the laws


@njit(cache=True, error_model="numpy")
def saturate_u1(p: Array, u1: float) -> float:
    """u1 within +-limit; NaN -> 0 (never actuate a value nobody computed)."""
    if u1 != u1:
        return 0.0
    lim = p[U1_LIM]
    return min(max(u1, -lim), lim)


@njit(cache=True, error_model="numpy")
def backstepping_errors(
    k1: float,
    k2: float,
    b_m: float,
    yd: float,
    yd1: float,
    yd2: float,
    yd3: float,
    y: float,
    x2: float,
    x3: float,
    d1: float,
    x2_rate_mps2: float,
    d1_rate_mps3: float,
) -> tuple[float, float, float, float]:
    """(e2, e3, beta2, beta2c') of paper eqs 36-44 from the estimates; pure.

    beta2 = (b/m - k1 - k2) x2 - d1 + yd'' + (k1 + k2) yd' - (1 + k1 k2) e1. Its calculable
    derivative (eq 44) goes through yd (d/dt), e1 (with x1' replaced by x2_hat), x2_hat' and
    d1_hat', the latter two the observer's right-hand sides with their innovation terms.
    """
    e1 = y - yd
    e2 = x2 - yd1 + k1 * e1
    beta2 = b_m * x2 - d1 + yd2 - k1 * x2 + k1 * yd1 - e1 - k2 * e2
    kk = 1.0 + k1 * k2
    beta2c_dot = (
        yd3 + (k1 + k2) * yd2 - kk * (x2 - yd1) + (b_m - k1 - k2) * x2_rate_mps2 - d1_rate_mps3
    )
    return e2, x3 - beta2, beta2, beta2c_dot


@njit(cache=True, error_model="numpy")
def _u1_from_numerator(p: Array, s: Array, numerator: float, ps_pa: float) -> float:
    g1_pos, g1_neg = g1_gains(p, s[S_Z], s[S_Z + 2], ps_pa)
    return saturate_u1(p, numerator / (g1_pos if numerator >= 0.0 else g1_neg))


@njit(cache=True, error_model="numpy")
def _observe(p: Array, c: Array, o: Array, s: Array, y: float) -> None:
    if s[S_STARTED] != 0.0:
        observer_update(p, c, o, s, y, s[S_U1], s[S_PS])
    else:
        observer_reset(s, y)
        s[S_STARTED] = 1.0


@njit(cache=True, error_model="numpy")
def _command(c: Array, s: Array, i: int, which: int, initial: float) -> float:
    """Command ``which`` (0: u1, 1: u2) of sample i (counted from the start): from the ring of
    the last ones, or ``initial`` before the first (or beyond the ring)."""
    n = int(s[S_NCMD])
    if i >= n:  # not issued yet: the latest is the best guess (it holds until replaced)
        i = n - 1
    if i < 0 or i < n - HISTORY:
        return initial
    return s[S_HIST + 2 * (i % HISTORY) + which]


@njit(cache=True, error_model="numpy")
def _spool_sample(c: Array, xs: float, vs: float, u: float) -> tuple[float, float, float]:
    """The spool model over one sample with the command u held: (xs, vs) after, mean opening."""
    a = C_SP
    return (
        c[a] * xs + c[a + 1] * vs + c[a + 4] * u,
        c[a + 2] * xs + c[a + 3] * vs + c[a + 5] * u,
        c[a + 6] * xs + c[a + 7] * vs + c[a + 8] * u,
    )


@njit(cache=True, error_model="numpy")
def _prv_sample(p: Array, c: Array, ps: float, u2: float) -> tuple[float, float]:
    """The PRV model over one sample with u2 held: (ps after, mean ps)."""
    cmd = supply_command_pa(p, u2)
    if c[C_PRV_A] <= 0.0:
        return cmd, cmd
    return cmd + (ps - cmd) * c[C_PRV_A], cmd + (ps - cmd) * c[C_PRV_M]


@njit(cache=True, error_model="numpy")
def _acting(
    p: Array, c: Array, s: Array, j: int, xs: float, vs: float, ps: float
) -> tuple[float, float, float, float, float]:
    """What acts on the plant during sample interval j (from t_j to t_j+1), given the models'
    state at t_j: (mean opening, mean ps, xs, vs, ps at t_j+1)."""
    u1 = _command(c, s, j - int(c[C_D1]), 0, 0.0)
    u2 = _command(c, s, j - int(c[C_D2]), 1, u2_for_pressure_v(p, c[C_FIXED_PS]))
    if c[C_SPOOL] != 0.0:
        xs, vs, u1_mean = _spool_sample(c, xs, vs, u1)
    else:
        u1_mean = u1
    ps, ps_mean = _prv_sample(p, c, ps, u2)
    return u1_mean, ps_mean, xs, vs, ps


@njit(cache=True, error_model="numpy")
def _observe_acting(p: Array, c: Array, o: Array, s: Array, y: float) -> None:
    """The compensated observer step: propagate with what acted over the last interval (the
    delayed commands, through the spool and PRV models), not with what was sent."""
    k = int(s[S_NCMD])  # the sample being stepped
    if s[S_STARTED] == 0.0:
        observer_reset(s, y)
        s[S_STARTED] = 1.0
        s[S_XS] = 0.0
        s[S_VS] = 0.0
        s[S_PSM] = s[S_PS]
        return
    u1_mean, ps_mean, xs, vs, ps = _acting(p, c, s, k - 1, s[S_XS], s[S_VS], s[S_PSM])
    observer_update(p, c, o, s, y, u1_mean, ps_mean)
    s[S_XS] = xs
    s[S_VS] = vs
    s[S_PSM] = ps


@njit(cache=True, error_model="numpy")
def _predict(
    p: Array, c: Array, o: Array, s: Array
) -> tuple[float, float, float, float, float, float]:
    """The observer's state predicted to t_k + D1 T, when the command computed now starts to
    act (open loop, with the commands in flight): (x1, x2, x3, x4, d1, ps then). Called once
    the tentative command of the sample being stepped is recorded."""
    k = int(s[S_NCMD]) - 1
    z0 = s[S_Z]
    z1 = s[S_Z + 1]
    z2 = s[S_Z + 2]
    z3 = s[S_Z + 3]
    z4 = s[S_Z + 4]
    xs = s[S_XS]
    vs = s[S_VS]
    ps = s[S_PSM]
    horizon = int(c[C_D1]) if c[C_PRED] != 0.0 else 0
    for h in range(horizon):
        u1_mean, ps_mean, xs, vs, ps_next = _acting(p, c, s, k + h, xs, vs, ps)
        g1_pos, g1_neg = g1_gains(p, z0, z2, ps_mean)
        f = (
            (g1_pos if u1_mean >= 0.0 else g1_neg) * u1_mean
            + phi2(p, z0, z1, z2, ps_mean)
            + c[C_G2_NOMINAL] * z1
        )
        n0 = o[0, 8] * z0 + o[0, 9] * z1 + o[0, 10] * z2 + o[0, 11] * z3 + o[0, 12] * z4
        n1 = o[1, 8] * z0 + o[1, 9] * z1 + o[1, 10] * z2 + o[1, 11] * z3 + o[1, 12] * z4
        n2 = o[2, 8] * z0 + o[2, 9] * z1 + o[2, 10] * z2 + o[2, 11] * z3 + o[2, 12] * z4
        n3 = o[3, 8] * z0 + o[3, 9] * z1 + o[3, 10] * z2 + o[3, 11] * z3 + o[3, 12] * z4
        n4 = o[4, 8] * z0 + o[4, 9] * z1 + o[4, 10] * z2 + o[4, 11] * z3 + o[4, 12] * z4
        z0 = n0 + o[0, 13] * f
        z1 = n1 + o[1, 13] * f
        z2 = n2 + o[2, 13] * f
        z3 = n3 + o[3, 13] * f
        z4 = n4 + o[4, 13] * f
        ps = ps_next
    if c[C_PRV_A] <= 0.0:  # static PRV: the pressure of the u2 acting then
        u2 = _command(c, s, k + horizon - int(c[C_D2]), 1, u2_for_pressure_v(p, c[C_FIXED_PS]))
        ps = supply_command_pa(p, u2)
    return z0, z1, z2, z3, z4, ps


@njit(cache=True, error_model="numpy")
def _push(s: Array, u1: float, u2: float) -> None:
    """Record the command of the sample being stepped (the next index)."""
    n = int(s[S_NCMD])
    s[S_HIST + 2 * (n % HISTORY)] = u1
    s[S_HIST + 2 * (n % HISTORY) + 1] = u2
    s[S_NCMD] = n + 1


@njit(cache=True, error_model="numpy")
def _set_last(s: Array, u1: float, u2: float) -> None:
    """Replace the command recorded last (a tentative one, once the final one is known)."""
    n = int(s[S_NCMD]) - 1
    s[S_HIST + 2 * (n % HISTORY)] = u1
    s[S_HIST + 2 * (n % HISTORY) + 1] = u2


@njit(cache=True, error_model="numpy")
def _pid(p: Array, c: Array, s: Array, y: float, yd: float) -> None:
    """PID on e = yd - y (m -> V), conditional integration as anti-windup, fixed supply."""
    period = c[C_PERIOD]
    e = yd - y
    s[S_ERROR] = -e
    if s[S_STARTED] == 0.0:
        s[S_E_PREV] = e
        s[S_STARTED] = 1.0
    derivative = (e - s[S_E_PREV]) / period
    s[S_E_PREV] = e
    trial_integral = s[S_INTEGRAL] + e * period
    u = c[C_KP] * e + c[C_KI] * trial_integral + c[C_KD] * derivative
    u_sat = saturate_u1(p, u)
    if u == u_sat or (u > u_sat) != (e > 0.0):  # integrate unless it deepens saturation
        s[S_INTEGRAL] = trial_integral
    s[S_U1] = u_sat


@njit(cache=True, error_model="numpy")
def _smc_law(
    p: Array,
    c: Array,
    z0: float,
    x2: float,
    x3: float,
    x4: float,
    ps: float,
    y: float,
    yd: float,
    yd1: float,
    yd2: float,
    yd3: float,
) -> float:
    """The SMC's u1 (design in controller.controllers' docstring) at the estimate given."""
    b_m = c[C_B_M]
    e = y - yd
    e_dot = x2 - yd1
    e_ddot = x3 - b_m * x2 - yd2
    c1 = c[C_SMC_C1]
    c2 = c[C_SMC_C2]
    sliding = e_ddot + c2 * e_dot + c1 * e
    sat = max(-1.0, min(1.0, sliding / c[C_SMC_PHI]))
    numerator = (
        -phi2(p, z0, x2, x3, ps)
        - x4
        + b_m * (x3 - b_m * x2)
        + yd3
        - c2 * e_ddot
        - c1 * e_dot
        - c[C_SMC_K1] * sat
    )
    g1_pos, g1_neg = g1_gains(p, z0, x3, ps)
    return saturate_u1(p, numerator / (g1_pos if numerator >= 0.0 else g1_neg))


@njit(cache=True, error_model="numpy")
def _smc(
    p: Array, c: Array, o: Array, s: Array, y: float, yd: float, yd1: float, yd2: float, yd3: float
) -> None:
    """Sliding mode on ESO estimates (design in controller.controllers' docstring)."""
    _observe(p, c, o, s, y)
    s[S_ERROR] = y - yd
    s[S_U1] = _smc_law(
        p, c, s[S_Z], s[S_Z + 1], s[S_Z + 2], s[S_Z + 3], s[S_PS], y, yd, yd1, yd2, yd3
    )


@njit(cache=True, error_model="numpy")
def _smc_compensated(
    p: Array,
    c: Array,
    o: Array,
    s: Array,
    y: float,
    yd: float,
    q0: float,
    q1: float,
    q2: float,
    q3: float,
) -> None:
    """The rig-aware SMC: observer with what acted, law at the predicted state (as
    :func:`_backstepping_compensated`, fixed supply pressure)."""
    _observe_acting(p, c, o, s, y)
    _push(s, s[S_U1], s[S_U2])  # tentative (fixed supply: only u1 changes), replaced below
    z0, x2, x3, x4, _, ps = _predict(p, c, o, s)
    s[S_ERROR] = y - yd
    y_pred = z0 + (y - s[S_Z])
    u_des = _smc_law(p, c, z0, x2, x3, x4, ps, y_pred, q0, q1, q2, q3)
    s[S_U1] = u_des
    _set_last(s, s[S_U1], s[S_U2])


@njit(cache=True, error_model="numpy")
def _backstepping_compensated(
    p: Array,
    c: Array,
    o: Array,
    s: Array,
    y: float,
    yd: float,
    q0: float,
    q1: float,
    q2: float,
    q3: float,
    v1: float,
    v2: float,
) -> None:
    """The rig-aware backstepping (docs/rig-compensation.md): the observer propagated with what
    acted; the supply law ahead by the u2 delay and the PRV lag (reference velocity and
    acceleration v1, v2 then); the law evaluated at the state predicted to when the command
    will act (reference q0..q3 then), with the pressure acting then."""
    _observe_acting(p, c, o, s, y)
    d1_now = s[S_Z + 4]
    if c[C_VARIABLE_PRESSURE] != 0.0:
        psd = variable_supply_pressure(
            p, c[C_U1_NOMINAL], c[C_MARGIN], c[C_USE_LOAD] != 0.0, v1, v2, d1_now
        )
        step = c[C_MAX_RATE] * c[C_PERIOD] / p[KRV]
        target = u2_for_pressure_v(p, psd)
        u2 = s[S_U2]
        s[S_U2] = min(max(target, u2 - step), u2 + step)  # rate limit
        s[S_PS] = supply_command_pa(p, s[S_U2])
    # the u2 just computed is in flight too: recorded now (with the old u1, replaced below) so
    # that the prediction sees it
    _push(s, s[S_U1], s[S_U2])
    z0, x2, x3, x4, d1, ps = _predict(p, c, o, s)
    s[S_ERROR] = y - yd
    innovation = y - s[S_Z]
    x2_rate_pred = x3 - c[C_B_M] * x2 + d1 + c[C_L2] * innovation
    d1_rate_pred = 0.0 if c[C_USE_NDO] == 0.0 else c[C_L2] / c[C_LAMBDA] * innovation
    y_pred = z0 + innovation  # the measured position carried forward by the prediction
    e2, e3, _, beta2c_dot = backstepping_errors(
        c[C_BS_K1],
        c[C_BS_K2],
        c[C_B_M],
        q0,
        q1,
        q2,
        q3,
        y_pred,
        x2,
        x3,
        d1,
        x2_rate_pred,
        d1_rate_pred,
    )
    numerator = -phi2(p, z0, x2, x3, ps) - x4 + beta2c_dot - e2 - c[C_BS_K3] * e3
    g1_pos, g1_neg = g1_gains(p, z0, x3, ps)
    u_des = saturate_u1(p, numerator / (g1_pos if numerator >= 0.0 else g1_neg))
    s[S_U1] = u_des
    _set_last(s, s[S_U1], s[S_U2])


@njit(cache=True, error_model="numpy")
def _backstepping(
    p: Array, c: Array, o: Array, s: Array, y: float, yd: float, yd1: float, yd2: float, yd3: float
) -> None:
    """Output-feedback backstepping (paper eqs 36-46): OFC, OFDC, OFDESC."""
    _observe(p, c, o, s, y)
    z0 = s[S_Z]
    x2 = s[S_Z + 1]
    x3 = s[S_Z + 2]
    x4 = s[S_Z + 3]
    d1 = s[S_Z + 4]
    if c[C_VARIABLE_PRESSURE] != 0.0:
        psd = variable_supply_pressure(
            p, c[C_U1_NOMINAL], c[C_MARGIN], c[C_USE_LOAD] != 0.0, yd1, yd2, d1
        )
        step = c[C_MAX_RATE] * c[C_PERIOD] / p[KRV]
        target = u2_for_pressure_v(p, psd)
        u2 = s[S_U2]
        s[S_U2] = min(max(target, u2 - step), u2 + step)  # rate limit
        s[S_PS] = supply_command_pa(p, s[S_U2])
    ps = s[S_PS]
    s[S_ERROR] = y - yd
    e2, e3, _, beta2c_dot = backstepping_errors(
        c[C_BS_K1],
        c[C_BS_K2],
        c[C_B_M],
        yd,
        yd1,
        yd2,
        yd3,
        y,
        x2,
        x3,
        d1,
        x2_rate(c, s, y),
        d1_rate(c, s, y),
    )
    numerator = -phi2(p, z0, x2, x3, ps) - x4 + beta2c_dot - e2 - c[C_BS_K3] * e3
    s[S_U1] = _u1_from_numerator(p, s, numerator, ps)


@njit(cache=True, error_model="numpy")
def step_compensated(
    p: Array,
    c: Array,
    o: Array,
    s: Array,
    y: float,
    yd: float,
    q0: float,
    q1: float,
    q2: float,
    q3: float,
    v1: float,
    v2: float,
) -> tuple[float, float]:
    """:func:`step` of the rig-aware variants: the reference now (yd, for the error), at the
    time the command will act (q0..q3), and the velocity and acceleration at the time the
    supply pressure will (v1, v2). PID has no model to compensate: the paper's law."""
    kind = int(c[C_KIND])
    s[S_YD] = yd
    if kind == PID:
        _pid(p, c, s, y, yd)
        _push(s, s[S_U1], s[S_U2])
    elif kind == SMC:
        _smc_compensated(p, c, o, s, y, yd, q0, q1, q2, q3)
    else:
        _backstepping_compensated(p, c, o, s, y, yd, q0, q1, q2, q3, v1, v2)
    return s[S_U1], s[S_U2]


@njit(cache=True, error_model="numpy")
def step(
    p: Array, c: Array, o: Array, s: Array, y: float, yd: float, yd1: float, yd2: float, yd3: float
) -> tuple[float, float]:
    """One sample: the measured position and the reference in, (u1_v, u2_v) out.

    The caller guarantees finite inputs (the Python API raises InvalidInput first)."""
    kind = int(c[C_KIND])
    s[S_YD] = yd
    if kind == PID:
        _pid(p, c, s, y, yd)
    elif kind == SMC:
        _smc(p, c, o, s, y, yd, yd1, yd2, yd3)
    else:
        _backstepping(p, c, o, s, y, yd, yd1, yd2, yd3)
    return s[S_U1], s[S_U2]


@njit(cache=True, error_model="numpy")
def step_on_trajectory(
    p: Array, c: Array, o: Array, s: Array, tr: Array, t: float, y: float
) -> tuple[float, float]:
    """:func:`step` (or :func:`step_compensated`) with the reference of the compiled trajectory
    ``tr``: one call."""
    yd, yd1, yd2, yd3 = reference_kernel(tr, t)
    if c[C_COMP] == 0.0:
        return step(p, c, o, s, y, yd, yd1, yd2, yd3)
    q0, q1, q2, q3 = reference_kernel(tr, t + c[C_D1] * c[C_PRED] * c[C_PERIOD])
    _, v1, v2, _ = reference_kernel(tr, t + c[C_ANTICIP])
    return step_compensated(p, c, o, s, y, yd, q0, q1, q2, q3, v1, v2)


@njit(cache=True, error_model="numpy")
def coast(p: Array, c: Array, o: Array, s: Array, y: float, missing: int) -> None:
    """``missing`` samples were lost before the one about to be stepped (measurement ``y``).

    PID: the error integral covers them (error held). Observer-based: the observer is propagated
    across the gap with the position interpolated linearly (its own first-order hold) and the
    last command held, so that the next step's update covers one period again."""
    if s[S_STARTED] == 0.0 or missing <= 0:
        return
    if int(c[C_KIND]) == PID:
        s[S_INTEGRAL] = s[S_INTEGRAL] + s[S_E_PREV] * c[C_PERIOD] * missing
        return
    if not math.isfinite(y):
        return
    y0 = s[S_Y_PREV]
    total = missing + 1
    for i in range(1, total):
        y_i = y0 + (y - y0) * i / total
        if c[C_COMP] != 0.0:  # the valve held the last command over the gap: so do the models
            _observe_acting(p, c, o, s, y_i)
            _push(s, s[S_U1], s[S_U2])
        else:
            observer_update(p, c, o, s, y_i, s[S_U1], s[S_PS])


@njit(cache=True, error_model="numpy")
def reset(p: Array, c: Array, s: Array) -> None:
    """Forget all state: the next step starts afresh at the fixed supply pressure."""
    s[S_STARTED] = 0.0
    s[S_U1] = 0.0
    s[S_U2] = u2_for_pressure_v(p, c[C_FIXED_PS])
    s[S_PS] = supply_command_pa(p, s[S_U2])
    s[S_ERROR] = 0.0
    s[S_INTEGRAL] = 0.0
    s[S_E_PREV] = 0.0
    s[S_NCMD] = 0.0
    s[S_XS] = 0.0
    s[S_VS] = 0.0
    s[S_PSM] = s[S_PS]


def new_state() -> Array:
    """A zeroed state vector (call :func:`reset` before use)."""
    return np.zeros(N_S)


def damping_over_mass(p: Array) -> float:
    return float(p[DAMP] / p[MASS])
