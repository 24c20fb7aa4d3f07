"""torchgpe's compiled kernels as PyTorch operators: the one seam between C and Python.

Every op lives in the ``torchgpe`` namespace of ``torch.library`` (``torch.ops.torchgpe``),
with a schema, a fake (meta) kernel for shapes, and its CPU kernel: a call of the C
library built at install time (:mod:`torchgpe._kernels`). ``torch.compile`` therefore sees
each op as one node of its graph, and ``torch.library.opcheck`` tests each registration.

This package passes tensors and plain numbers in and out, and imports nothing from the
domain modules (geometry, contact, forces, estimation). Those keep the mathematics: they
register the ops' derivative rules (``torch.library.register_autograd``) and their
PyTorch twins, the implementation for other devices and the reference the kernels are
tested against.

=================================  ===================================================
op                                 what it computes
=================================  ===================================================
``torchgpe::gd_pairs``             growth distances of posed piece pairs (eq. 7), the
                                   checks of the contract included
``torchgpe::gd_pairs_vjp``         its reverse-mode derivative (eq. 9)
``torchgpe::gd_solve``             eq. 7 for a flat batch of posed pairs, and the
                                   support terms the implicit derivatives read
``torchgpe::gd_posed``             object poses against one environment pose, with
                                   the implicit tangents along pose directions
``torchgpe::socp_solve``           the contact-force SOCP's central point (eq. 10)
``torchgpe::socp_sensitivity``     the SOCP's implicit sensitivity solve
``torchgpe::model_linearize``      a contact model's residuals and Jacobian (eq. 11)
``torchgpe::lm_solve``             a whole Levenberg-Marquardt estimate
=================================  ===================================================
"""

from __future__ import annotations

from . import forces, growth_distance, model
from ._library import OPS, kernels_available, register_twin

__all__ = ["OPS", "forces", "growth_distance", "kernels_available", "model", "register_twin"]
