"""The wire format: frames, profiles, the codec, E2E protection, CAN bit timing.

``dbc/`` is the only description of the frames; a profile (``dbc/*.toml``) maps logical I/O
(position, command, telemetry) to its messages. Holds: ``types`` (:class:`Frame`, decoded values,
the sample counter's arithmetic, :class:`Quantisation`), ``profile`` (TOML + DBC compiled into a
:class:`Profile`, found with ``importlib.resources``), ``codec`` (SI values <-> bytes, one
compiled path), ``e2e`` (AUTOSAR E2E profile 1 CRC and alive counter, docs/protocol.md),
``frames`` (frame builders), ``canbits`` (exact stuffed bit counts, for the bus-timing model).

May import: ``hil.core``, ``plant_emulator.jit``/``params``/``errors``, cantools, numpy, numba.
Never ``can`` (a frame here is bytes and an ID; the bus room turns it into a python-can message),
nodes, physics or control.
"""
