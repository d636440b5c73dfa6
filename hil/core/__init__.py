"""Shared vocabulary of the bridge, no I/O beyond files: errors, clocks, counters, scenario,
records, parameter files, rig settings, progress and signal handling.

Holds: ``errors`` (the one exception tree, rooted in :class:`plant_emulator.errors.HilError`),
``clock`` (injectable monotonic and fake clocks), ``counters`` (counted rejections, a
rate-limited log), ``scenario`` (:class:`~hil.core.scenario.Scenario`: trajectory, rate,
duration, plant model), ``records`` (the series every run records, :class:`SimResult`),
``config`` (plant parameters from ``paper`` or a TOML file), ``rig`` (the emulated rig's dynamics
settings), ``files`` (JSON/NPZ writers), ``progress``, ``signals``.

May import: ``plant_emulator`` (parameters, errors, kernels for records), ``controller``
(trajectories, configuration), the standard library and numpy. Never another ``hil`` room.
"""
