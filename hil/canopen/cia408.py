"""The CiA 408 device state machine of a proportional valve. Pure: words in, state out.

Status word 0x6041 bits 3..0 (R M H D) encode the state; the control word 0x6040 uses the same
bits. The fault states have R = 0.

=================  ========  ==========================================================
state              bits 3..0 output
=================  ========  ==========================================================
INIT               1000b     disabled (spool spring-centred, PRV at its minimum)
DISABLED           1001b     disabled
HOLD               1011b     the hold setpoint (0x6314:01 / 0x6394:01), not "zero"
ACTIVE             1111b     the setpoint (0x6300:01 / 0x6380:01)
FAULT_DISABLED     0001b     disabled
FAULT_HOLD         0011b     the hold setpoint
=================  ========  ==========================================================

Transitions taken by a control word (CiA 408 v2.2 Table 7 as read in the public sources; one
transition per evaluation, so enabling climbs 0x08 -> 0x09 -> 0x0B -> 0x0F with each step
visible on 0x6041, and a cyclic control word of 0x0F climbs one step per cycle):

* INIT -> DISABLED: D = 1; DISABLED -> HOLD: H = D = 1; HOLD -> ACTIVE: M = H = D = 1 and the
  device mode 0x6042 is 1 (setpoint via bus); otherwise the valve stays in HOLD and counts it;
* ACTIVE -> HOLD: M = 0; HOLD -> DISABLED: M = H = 0; DISABLED -> INIT: M = H = D = 0;
* FAULT_HOLD -> FAULT_DISABLED: R = M = 0, H = 0, D = 1 (x001b);
* fault reset: a rising edge of bit 3 (previous word R = 0, this word R = 1), FAULT_HOLD -> HOLD
  and FAULT_DISABLED -> DISABLED, refused while the fault's cause persists (a lost heartbeat).
  A level of bit 3 resets nothing.

A fault detected by the device (RPDO timeout, heartbeat loss, ...) leads to FAULT_HOLD from HOLD
or ACTIVE and to FAULT_DISABLED from the other states (there is no FAULT_INIT here).
"""

from __future__ import annotations

from enum import IntEnum

R_BIT, M_BIT, H_BIT, D_BIT = 0x8, 0x4, 0x2, 0x1
WARNING_BIT = 0x20  # status word bit 5: a warning is active


class ValveState(IntEnum):
    """The device states, valued as their status-word bits 3..0."""

    INIT = 0b1000
    DISABLED = 0b1001
    HOLD = 0b1011
    ACTIVE = 0b1111
    FAULT_DISABLED = 0b0001
    FAULT_HOLD = 0b0011

    @property
    def is_fault(self) -> bool:
        return not self & R_BIT

    @property
    def holds(self) -> bool:
        """The output is the hold setpoint."""
        return self in (ValveState.HOLD, ValveState.FAULT_HOLD)


#: Control words of the climb and the descent.
CONTROL_WORDS = {
    ValveState.INIT: 0x08,
    ValveState.DISABLED: 0x09,
    ValveState.HOLD: 0x0B,
    ValveState.ACTIVE: 0x0F,
}


def state_of_status(status_word: int) -> ValveState | None:
    """The state a status word reports (None: bits 3..0 are no state)."""
    try:
        return ValveState(status_word & 0xF)
    except ValueError:
        return None


def step(
    state: ValveState,
    previous_cw: int,
    cw: int,
    bus_mode: bool = True,
    reset_allowed: bool = True,
) -> ValveState:
    """One evaluation of a written control word ``cw`` (``previous_cw``: the word it replaces)."""
    bits = cw & 0xF
    rising_r = not previous_cw & R_BIT and bits & R_BIT
    if state.is_fault:
        if rising_r:
            if not reset_allowed:
                return state
            return ValveState.HOLD if state == ValveState.FAULT_HOLD else ValveState.DISABLED
        if state == ValveState.FAULT_HOLD and bits & 0x7 == 0b001:
            return ValveState.FAULT_DISABLED
        return state
    m, h, d = bits & M_BIT, bits & H_BIT, bits & D_BIT
    if state == ValveState.INIT:
        return ValveState.DISABLED if d else state
    if state == ValveState.DISABLED:
        if h and d:
            return ValveState.HOLD
        if not (m or h or d):
            return ValveState.INIT
        return state
    if state == ValveState.HOLD:
        if m and h and d:
            return ValveState.ACTIVE if bus_mode else state
        if not (m or h):
            return ValveState.DISABLED
        return state
    # ACTIVE
    return ValveState.HOLD if not m else state


def fault(state: ValveState) -> ValveState:
    """The fault reaction: FAULT_HOLD from HOLD/ACTIVE (and FAULT_HOLD), else FAULT_DISABLED."""
    if state in (ValveState.HOLD, ValveState.ACTIVE, ValveState.FAULT_HOLD):
        return ValveState.FAULT_HOLD
    return ValveState.FAULT_DISABLED


def output(state: ValveState, setpoint: int, hold_setpoint: int) -> int | None:
    """The setpoint in force (device units), None when the output stage is disabled."""
    if state == ValveState.ACTIVE:
        return setpoint
    if state.holds:
        return hold_setpoint
    return None
