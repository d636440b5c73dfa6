"""One table per run: the plant's and the controller's records merged, with derived columns.

Used by the offline loop and by the results of a run over CAN alike, so both tables have the
same columns (``hil.core.records.SERIES``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from controller import kernels as ctrl_kernels
from hil.core.records import SERIES
from plant_emulator.hydraulics import params_array
from plant_emulator.params import PlantParams


@njit(cache=True, error_model="numpy")
def _lumped_series(
    p_ctrl: NDArray[np.float64],
    y: NDArray[np.float64],
    v: NDArray[np.float64],
    x3: NDArray[np.float64],
    x3_rate: NDArray[np.float64],
    u1: NDArray[np.float64],
    ps: NDArray[np.float64],
    lumped: NDArray[np.float64],
) -> None:
    """x3' minus the controller model's g1 u1 + phi2 at the true state: the ESO's x4 target."""
    for k in range(y.shape[0]):
        lumped[k] = ctrl_kernels.lumped_disturbance(
            p_ctrl, y[k], v[k], x3[k], x3_rate[k], u1[k], ps[k]
        )


def lumped_x4(plant: dict[str, NDArray[np.float64]], nominal: PlantParams) -> NDArray[np.float64]:
    """The true x3' - (g1 u1 + phi2) of the ``nominal`` model along the plant's record."""
    cols = ("y_m", "v_mps", "x3_mps2", "x3_rate_mps3", "u1_v", "ps_pa")
    arrays = [np.ascontiguousarray(plant[c], dtype=np.float64) for c in cols]
    lumped = np.full(arrays[0].shape[0], np.nan)
    y, v, x3, x3_rate, u1, ps = arrays
    _lumped_series(params_array(nominal), y, v, x3, x3_rate, u1, ps, lumped)
    return lumped


def merge_series(
    plant: dict[str, NDArray[np.float64]],
    ctrl: dict[str, NDArray[np.float64]],
    nominal: PlantParams,
) -> dict[str, NDArray[np.float64]]:
    """The full SERIES table from the plant's and the controller's records of the same samples.

    ``nominal`` is the controller's nominal plant model (``ControllerConfig.model``): the
    lumped_x4_mps3 column is computed with it."""
    out = {**plant, **ctrl}
    out["error_m"] = plant["y_m"] - ctrl["yd_m"]
    out["lumped_x4_mps3"] = lumped_x4(plant, nominal)
    return {name: out[name] for name in SERIES}
