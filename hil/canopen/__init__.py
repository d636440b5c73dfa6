"""A real CANopen network for the rig: CiA 408 proportional valves and a CiA 406 position sensor.

Rooms, as everywhere in this project:

* device descriptions: the EDS files and the network profile ``cia408.toml`` in ``dbc/``
  (:mod:`hil.canopen.eds` writes the EDS files, :mod:`hil.canopen.profile` reads the profile);
* pure device logic, no I/O and no clock (time is an argument): the object dictionary with its
  SDO server (:mod:`~hil.canopen.od`), NMT and heartbeat (:mod:`~hil.canopen.nmt`), the PDO engine
  (:mod:`~hil.canopen.pdo`), the CiA 408 device state machine (:mod:`~hil.canopen.cia408`), the
  CiA 406 sensor (:mod:`~hil.canopen.cia406`) and the three devices (:mod:`~hil.canopen.devices`);
* the applications and their thin bus runners: the emulator (:mod:`~hil.canopen.plant`, three
  devices plus the physics) and the controller (:mod:`~hil.canopen.master` the CANopen master,
  :mod:`~hil.canopen.controller` the loop with the project's controllers).

Inside this package ``import canopen`` is the third-party library (absolute imports): it serves
the SDO protocol, EDS parsing and, in tests, a third-party master. The 1 kHz data path does not
go through its Notifier thread.
"""
