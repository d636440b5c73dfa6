"""Plant-side faults of the emulator: what a broken sensor or valve does (see hil.faults.spec).

Pure: the emulator asks, at scenario time t, what the sensor reports and what the valves do.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from hil.faults.spec import FaultRule


@dataclass
class PlantFaults:
    rules: list[FaultRule]
    seed: int = 0
    injected: dict[str, int] = field(default_factory=dict)
    first_t: dict[str, float] = field(default_factory=dict)  # when each fault first acted

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self._frozen_y: float | None = None
        self._stuck_u1: float | None = None
        self._spiked = False

    def _hit(self, rule: FaultRule, t: float) -> None:
        self.injected[rule.kind] = self.injected.get(rule.kind, 0) + 1
        self.first_t.setdefault(rule.kind, t)

    def sensor(self, t: float, y: float) -> float | None:
        """The position the sensor reports at t (None: no frame at all)."""
        out: float | None = y
        for r in self.rules:
            if r.kind == "sensor_spike":
                if not self._spiked and t >= r.t1:
                    self._spiked = True
                    self._hit(r, t)
                    out = (out if out is not None else y) + r.params["m"]
                continue
            if not r.active(t):
                if r.kind == "sensor_freeze":
                    self._frozen_y = None
                continue
            if r.kind == "sensor_freeze":
                if self._frozen_y is None:
                    self._frozen_y = y
                self._hit(r, t)
                out = self._frozen_y
            elif r.kind == "sensor_noise" and out is not None:
                self._hit(r, t)
                out = out + self._rng.gauss(0.0, r.params["sigma_m"])
            elif r.kind == "sensor_quantise" and out is not None:
                self._hit(r, t)
                step = r.params["step_m"]
                out = round(out / step) * step
            elif r.kind == "sensor_dropout":
                self._hit(r, t)
                out = None
        return out

    def spool(self, t: float, u1: float) -> float:
        """The spool command the valve really follows at t."""
        for r in self.rules:
            if r.kind != "spool_stuck":
                continue
            if r.active(t):
                if self._stuck_u1 is None:
                    self._stuck_u1 = u1
                self._hit(r, t)
                return self._stuck_u1
            self._stuck_u1 = None
        return u1

    def prv_time_constant(self, t: float, nominal: float) -> float:
        for r in self.rules:
            if r.kind == "prv_slow" and r.active(t):
                self._hit(r, t)
                return r.params["tau_s"]
        return nominal
