"""Real-time settings and the floor: what the host allows and what it can do at best.

Holds: ``settings`` (priority, affinity, memory locking, the wait strategy: each asked for
separately, a refusal recorded with its reason), ``floor`` (the minimal two-process ping-pong on the same transport, measured in
the same run as the loop it judges).

May import: ``hil.bus``, ``hil.wire``, ``hil.core``.
"""
