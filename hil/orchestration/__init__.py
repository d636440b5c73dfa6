"""Several processes, one experiment: launch, handshake, collect.

Holds: ``launch`` (spawn the emulator and the controller on one bus, the readiness lines,
process faults, interrupts), ``results`` (a run's files -> :class:`SimResult`), ``inprocess``
(both nodes in one process, two threads, on a python-can bus: tests and notebooks), ``jitter`` (the timing
benchmark against its floor), ``campaign`` (the fault matrix and its judgement).

May import: ``hil.apps``, ``hil.analysis`` and everything below.
"""
