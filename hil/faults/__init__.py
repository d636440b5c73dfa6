"""Injected faults: on the bus, and in the plant.

Holds: ``spec`` (the ``--faults`` grammar: drop, delay, corrupt, duplicate, reorder, ...),
``bus`` (:class:`FaultInjectionBus`, a python-can bus wrapping another one, registered as the
``hil_faults`` interface), ``plant`` (spool stuck, PRV lag, sensor faults, applied by the
emulator).

May import: ``hil.bus``, ``hil.rt``, ``hil.wire``, ``hil.core``, ``plant_emulator`` parameters.
"""
