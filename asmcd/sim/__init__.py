"""The simulated cylinder: rig parameters, the paper model and the hydraulic model.

``make_plant("hydraulic" | "paper", load_rig_params(), seed)`` returns a
:class:`~asmcd.sim.plant.Plant`. Importing this package does not import numba;
the compiled kernel is loaded when the first hydraulic plant is made.
"""

from asmcd.sim.params import RigParams, load_rig_params
from asmcd.sim.plant import Plant, make_plant

__all__ = ["Plant", "RigParams", "load_rig_params", "make_plant"]
