"""The hardware layer: one interface per device kind, production drivers and emulators.

- :mod:`drivers.base`: the Encoder and Valve interfaces and the driver registry.
- :mod:`drivers.heidenhain`: Heidenhain ND readout over RS-232 (pyserial).
- :mod:`drivers.cia408`: Bosch Rexroth servo valve as a CANopen CiA 408 device.
- :mod:`drivers.emulators`: the device side of each protocol, for tests and the demo.
"""
