"""The device side of each protocol: an ND readout and a CiA 408 valve node.

Emulators are drivers too: they speak the same bytes and frames as the hardware,
so the demo, the tests and production share one code path on the host side.
"""
