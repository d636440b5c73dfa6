"""Offline work: the simulated closed loop, metrics, reports, plots, studies.

Holds: ``sim`` (the offline loop, compiled, equal to lockstep HIL), ``series`` (merging the
nodes' records, the lumped disturbance seen by the nominal model), ``report`` (metrics, energy
tables), ``plots`` (matplotlib, only here), ``batch`` (many runs on local cores), ``rigstudy``,
``timing`` (latency and jitter statistics), ``resolution`` (a profile's wire resolution).

May import: ``hil.bus`` (for timing models), ``hil.wire``, ``hil.core``, ``controller``,
``plant_emulator``. Never a node or a process launcher.
"""
