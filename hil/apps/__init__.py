"""The composition roots: one process each, from parsed options to a running node.

Holds: ``controller`` (``hil controller``: bus + codec + controller node + runner; the binary
that moves to a real rig: no plant model, no analysis, no plots, checked by import-linter and by
``tests/test_architecture.py``), ``plant`` (``hil plant``: the emulator, time master on the bus),
``options`` and ``scenario_options`` (the option sets the applications are built from).

May import: ``hil.nodes`` and everything below; ``hil.apps.plant`` may use the physics.
"""
