"""Compile (or load from numba's cache) every kernel a node calls, before its first sample.

A node calls :func:`warm_up` during start-up, so that no compilation ever happens inside the loop;
the seconds it took go into the start-up output and the node's JSON (``compile_s``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hil.canbits import frame_bits, frame_bits_many
from plant_emulator import kernels as plant_kernels
from plant_emulator.hydraulics import params_array
from plant_emulator.params import PlantParams


def warm_up(codec: Any = None, controller: Any = None) -> float:
    """Run each compiled kernel once with the loop's argument types; returns the seconds taken.

    ``codec`` (a :class:`hil.codec.Codec`) and ``controller`` (a
    :class:`controller.controllers.Controller`) are exercised on throwaway copies: their state is
    not touched."""
    t0 = time.perf_counter()
    p = params_array(PlantParams())
    energy = np.zeros(plant_kernels.N_POWER)
    for model in (plant_kernels.PHYSICAL_ID, plant_kernels.REDUCED_ID):
        x = np.array([0.0, 0.0, 1.6e6, 3.4e6, 5e6][: 5 if model == 0 else 4])
        plant_kernels.advance_substeps(model, 0.0, 0, 1, x, 0.1, 2.0, p, 1e-4, energy)
    frame_bits(0x100, bytes(8))
    frame_bits_many([(0x100, bytes(8), False)])
    if controller is not None:
        twin = type(controller)(controller.config, controller.trajectory, controller.period_s)
        twin.step(0.0, 0.0)
        twin.step(twin.period_s, 1e-6)
        twin.coast(1e-6, 1)
        twin.reference(0.0)
    if codec is not None:
        warm = getattr(codec, "warm_up", None)
        if callable(warm):
            warm()
    return time.perf_counter() - t0
