"""Plant parameters as a flat array, and the hydraulic relations both rooms share (compiled).

The compiled hot path (``plant_emulator.kernels``, ``controller.kernels``) takes parameters as
one float64 array built once from :class:`~plant_emulator.params.PlantParams` by
:func:`params_array`; the index constants below name its entries. Keeping the layout here, with
the pure relations of the paper's eq 11 (chamber volumes and the geometry of g1, g2, g3), lets the
controller use its *nominal* plant model without importing the plant's dynamics.

Every function here is ``numba.njit(cache=True)``; with ``NUMBA_DISABLE_JIT=1`` the same source
runs as plain Python (debugging, coverage). No I/O.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from plant_emulator.params import PlantParams

# --------------------------------------------------------------------------- parameter layout
A1 = 0  # piston area (m^2)
A2 = 1  # rod-side area (m^2)
PR = 2  # tank pressure (Pa)
V01 = 3  # dead volume, piston side (m^3)
V02 = 4  # dead volume, rod side (m^3)
BE = 5  # bulk modulus (Pa)
CT = 6  # internal leakage (m^5/(N s))
MASS = 7  # moving mass (kg)
DAMP = 8  # viscous damping b (N s/m)
KT = 9  # valve gain kt (m^3/(s V Pa^0.5))
KRV = 10  # PRV gain (Pa/V)
U1_LIM = 11  # PDV command limit (V)
U2_MIN = 12  # PRV command range (V)
U2_MAX = 13
PRV_TAU = 14  # PRV lag (s); 0: static
Y_MIN = 15  # stroke (m)
Y_MAX = 16
K_STOP = 17  # end-stop stiffness (N/m)
B_STOP = 18  # end-stop damping (N s/m)
DP_T = 19  # orifice laminar band (Pa)
P_MIN = 20  # cavitation floor (Pa)
Q_PUMP = 21  # pump flow for the energy accounting (m^3/s)
D1_AMP = 22  # d1 = D1_AMP sin(D1_OMEGA t), m/s^2
D1_OMEGA = 23
D2_AMP = 24  # d2 = D2_AMP sin(D2_OMEGA t), m/s^3
D2_OMEGA = 25
SPOOL_WN = 26  # spool natural frequency, rad/s (0: no spool dynamics)
SPOOL_ZETA = 27
SPOOL_RATE = 28  # V/s
SPOOL_DEADBAND = 29  # V
PRV_RATE = 30  # Pa/s
N_PARAMS = 31

#: PlantParams field (or disturbance field) behind each index, in order.
_FIELDS = (
    "area_piston_m2",
    "area_rod_side_m2",
    "tank_pressure_pa",
    "dead_volume_piston_m3",
    "dead_volume_rod_side_m3",
    "bulk_modulus_pa",
    "leakage_m5_per_ns",
    "mass_kg",
    "damping_nspm",
    "valve_gain",
    "prv_gain_pa_per_v",
    "u1_limit_v",
    "u2_min_v",
    "u2_max_v",
    "prv_time_constant_s",
    "stroke_min_m",
    "stroke_max_m",
    "end_stop_stiffness_npm",
    "end_stop_damping_nspm",
    "orifice_transition_pa",
    "min_pressure_pa",
    "pump_flow_m3ps",
)
_DISTURBANCE_FIELDS = ("d1_amp_mps2", "d1_omega_radps", "d2_amp_mps3", "d2_omega_radps")


@functools.lru_cache(maxsize=256)
def _cached_array(p: PlantParams) -> NDArray[np.float64]:
    values = [float(getattr(p, f)) for f in _FIELDS]
    values += [float(getattr(p.disturbance, f)) for f in _DISTURBANCE_FIELDS]
    values += [
        2.0 * math.pi * p.spool_bandwidth_hz,
        p.spool_damping,
        p.spool_rate_limit_v_per_s,
        p.spool_deadband_v,
        p.prv_rate_limit_pa_per_s,
    ]
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


def params_array(p: PlantParams) -> NDArray[np.float64]:
    """The flat float64 array of ``p`` (read-only, cached: built once per distinct params)."""
    return _cached_array(p)


# --------------------------------------------------------------------------- shared relations


@njit(cache=True, error_model="numpy")
def supply_command_pa(p: NDArray[np.float64], u2_v: float) -> float:
    """Static PRV characteristic ps = krv*sat(u2)."""
    u2 = min(max(u2_v, p[U2_MIN]), p[U2_MAX])
    return p[KRV] * u2


@njit(cache=True, error_model="numpy")
def u2_for_pressure_v(p: NDArray[np.float64], ps_pa: float) -> float:
    """Inverse PRV characteristic, saturated to the PRV's range (NaN -> minimum pressure)."""
    if ps_pa != ps_pa:  # NaN: never command a pressure nobody computed
        return p[U2_MIN]
    return min(max(ps_pa / p[KRV], p[U2_MIN]), p[U2_MAX])


@njit(cache=True, error_model="numpy")
def spool_opening(p: NDArray[np.float64], xs_v: float) -> float:
    """The opening the flow sees for a spool at xs (V of command): saturated at the stroke,
    nothing inside the deadband (overlap)."""
    lim = p[U1_LIM]
    x = min(max(xs_v, -lim), lim)
    db = p[SPOOL_DEADBAND]
    if db <= 0.0:
        return x
    if x > db:
        return x - db
    if x < -db:
        return x + db
    return 0.0


@njit(cache=True, error_model="numpy")
def chamber_volumes(p: NDArray[np.float64], y: float) -> tuple[float, float]:
    """(V1, V2), guarded against collapsing inside an end stop (sub-millimetre penetration)."""
    v01 = p[V01]
    v02 = p[V02]
    v1 = max(v01 + p[A1] * y, 0.05 * v01)
    v2 = max(v02 - p[A2] * y, 0.05 * v02)
    return v1, v2


@njit(cache=True, error_model="numpy")
def g_functions(p: NDArray[np.float64], y: float) -> tuple[float, float]:
    """(A1/V1 + A2/V2, A1^2/V1 + A2^2/V2): the geometry in g1, g2, g3 (paper eq 11)."""
    vol1, vol2 = chamber_volumes(p, y)
    a1 = p[A1]
    a2 = p[A2]
    return a1 / vol1 + a2 / vol2, a1 * a1 / vol1 + a2 * a2 / vol2


@njit(cache=True, error_model="numpy")
def orifice_flow(k_u: float, dp: float, dp_t: float) -> float:
    """Regularised turbulent orifice: k_u * dp / (dp^2 + dp_t^2)^(1/4) (-> k_u*ssqrt(dp))."""
    return k_u * dp / math.sqrt(math.sqrt(dp * dp + dp_t * dp_t))
