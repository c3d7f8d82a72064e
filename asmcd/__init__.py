"""asmcd: position control of a hydraulic cylinder by adaptive sliding-mode control.

Implements "Position Control based ASMC for Hydraulic Cylinder Actuator" (eq. 5-9)
as a fixed-period controller daemon; see README.md for the map of the package.
"""

__version__ = "0.1.0"
