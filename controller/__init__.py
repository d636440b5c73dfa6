"""Estimation and control: ESO/NDO observers and the paper's five controllers (no I/O)."""

from controller.controllers import (
    CONTROLLER_NAMES,
    BacksteppingGains,
    Controller,
    ControllerConfig,
    PidGains,
    SmcGains,
    make_controller,
)
from controller.observer import ExtendedStateObserver, ObserverParams
from controller.supply_pressure import SupplyPressureParams, variable_supply_pressure
from controller.trajectory import Cycle, PointToPoint, Sine, Trajectory, parse_trajectory

__all__ = [
    "CONTROLLER_NAMES",
    "BacksteppingGains",
    "Controller",
    "ControllerConfig",
    "Cycle",
    "ExtendedStateObserver",
    "ObserverParams",
    "PidGains",
    "PointToPoint",
    "Sine",
    "SmcGains",
    "SupplyPressureParams",
    "Trajectory",
    "make_controller",
    "parse_trajectory",
    "variable_supply_pressure",
]
