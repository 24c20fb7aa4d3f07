"""Data from an independent simulator (MuJoCo) for the experiments and examples.

``peg_in_hole``: the Table I study (Sec. V-A). ``dishes``: dish placing (Sec. V-B).
``generation``: the executors (serial, a process pool, Ray) that run the simulations.
"""

from . import dishes, generation
from .generation import map_tasks
from .peg_in_hole import (PegDataset, PegInHoleSpec, Touch, generate_datasets, hex_peg,
                          nominal_model, offset_prior, peg_world_pose, perturbed_peg,
                          rect_peg, sample_offsets, simulate_touches)

__all__ = ["dishes", "generation", "map_tasks", "PegInHoleSpec", "PegDataset", "Touch",
           "rect_peg", "hex_peg", "perturbed_peg", "generate_datasets", "simulate_touches",
           "sample_offsets", "nominal_model", "offset_prior", "peg_world_pose"]
