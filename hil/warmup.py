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


def warm_everything(profiles: tuple[str, ...] = ("default", "canopen")) -> float:
    """Compile (or load) every kernel the project has: nodes, codec, offline loop, analysis."""
    from controller import CONTROLLER_NAMES, ControllerConfig, make_controller
    from controller.trajectory import Sine
    from hil.codec import Codec, load_profile
    from hil.sim import Scenario, simulate

    t0 = time.perf_counter()
    for name in CONTROLLER_NAMES:
        warm_up(None, make_controller(name, ControllerConfig(), Sine(), 1e-3))
        for plant in ("physical", "reduced"):
            simulate(name, Scenario(duration_s=0.005, plant_model=plant))
    for profile in profiles:
        warm_up(Codec(load_profile(profile)))
    from hil.wire import WireModel

    simulate("pid", Scenario(duration_s=0.005), quantisation=WireModel("default").quantisation())
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.warmup``: fill numba's cache (e.g. before a CI stage in another machine:
    with ``NUMBA_CPU_NAME=generic`` the cached code runs on any x86-64 CPU)."""
    import argparse

    from plant_emulator.jit import CACHE_DIR

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--profiles", default="default,canopen", help="device profiles to compile")
    args = p.parse_args(argv)
    seconds = warm_everything(tuple(s for s in args.profiles.split(",") if s))
    print(f"compiled or loaded every kernel in {seconds:.1f} s (cache {CACHE_DIR})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
