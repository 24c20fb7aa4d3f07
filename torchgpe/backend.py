"""Which path a model's computation takes: the one place that decides it.

Two paths compute the same numbers:

- ``"compiled"``: torchgpe's C kernels (built at install time, see ``_kernels.py``). The
  contact model's values and Jacobian (:meth:`ContactModel.linearize`, and its values-only
  forward) are one call, and so is the whole Gauss-Newton estimate. It is chosen by what
  the parts can do, not by their classes: a float64 CPU model whose sensor is a
  :class:`~torchgpe.estimation.WrenchReadout` (its reading a linear map of the contact
  wrench: every built-in sensor, and a user's own with a ``readout()``) and whose force
  layer is the native one; for the estimate, also a parameterization that is a
  :class:`~torchgpe.estimation.PoseBasis` (:class:`~torchgpe.PoseOffset`, any basis,
  ``PlanarGraspOffset`` included) and at most one :class:`~torchgpe.PriorTerm`. A
  subclass that overrides a sensor's ``forward`` or ``linearize`` without its
  ``readout`` (or a parameterization's without its ``pose_basis``) takes PyTorch, since
  the two might no longer agree.
- ``"torch"``: PyTorch operations, for everything else: other devices and dtypes,
  sensors and parameterizations without those capabilities, autograd through the model.
  It is also the reference the compiled path is tested against.

:func:`select` names the path and says why. ``backend="auto"`` (the default of
:class:`~torchgpe.ContactModel` and the estimators) takes the compiled path wherever it
applies; ``"compiled"`` raises a ``ValueError`` with the reason where it does not;
``"torch"`` always takes PyTorch. ``TORCHGPE_NO_CKERNEL=1`` turns the compiled path off
for the whole process.
"""

from __future__ import annotations

import torch

__all__ = ["BACKENDS", "select", "check_backend"]

#: the values of every ``backend`` argument
BACKENDS = ("auto", "compiled", "torch")
#: the most parameters the compiled model's tangents and the compiled estimate take
_MAX_TANGENTS = 64


def check_backend(backend) -> str:
    """``backend`` itself, or a ``ValueError`` that names the argument."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def _capability_reason(obj, capability: str, computation: tuple, what: str,
                       needs: str) -> str | None:
    """Why ``obj`` cannot take the compiled path through its ``capability`` method, or
    None: it has none, or a class of its own overrides one of the ``computation`` methods
    (what the compiled path replaces) below the class that defines ``capability``, so the
    two might no longer agree."""
    cls = type(obj)
    if not callable(getattr(obj, capability, None)):
        return (f"the {what} is a {cls.__name__}, which has no {capability}() ({needs})")
    owner = next((k for k in cls.__mro__ if capability in vars(k)), cls)
    for k in cls.__mro__:
        if k is owner:
            break
        over = [name for name in computation if name in vars(k)]
        if over:
            return (f"the {what}'s class {k.__name__} overrides {', '.join(over)} but not "
                    f"{capability}(), which the compiled path would read instead")
    return None


def _model_reason(model) -> str | None:
    """Why the compiled model cannot evaluate ``model``, or None."""
    from . import _kernels

    if not _kernels.available():
        return f"the compiled kernels are not available ({_kernels.unavailable_reason()})"
    if model.environment_pose.device.type != "cpu":
        return f"the model is on {model.environment_pose.device} (compiled: CPU only)"
    if model.dtype != torch.float64:
        return f"the model is {model.dtype} (compiled: float64 only)"
    reason = _capability_reason(model.sensor, "readout",
                                ("forward", "__call__", "linearize", "frame_pose"), "sensor",
                                "the compiled path reads a WrenchReadout: a linear map of "
                                "the contact wrench")
    if reason is not None:
        return reason
    chain = getattr(getattr(model.sensor, "torques", model.sensor), "chain", None)
    if chain is not None and chain.dtype != torch.float64:
        return f"the sensor's kinematic chain is {chain.dtype} (compiled: float64 only)"
    layer = model.force_layer
    if layer.solver != "native":
        return f"the force layer's solver is {layer.solver!r} (compiled: 'native')"
    if layer.whitener is not None:
        return "the force layer has its own covariance (compiled: the model's only)"
    if model.environment_pose.ndim != 1:
        return "the environment has a batch of poses (compiled: one pose)"
    if model.num_parameters > _MAX_TANGENTS:
        return f"the model has {model.num_parameters} parameters (compiled: at most {_MAX_TANGENTS})"
    return None


def _estimate_reason(model) -> str | None:
    """Why the compiled estimate cannot run on ``model``, or None."""
    from . import _kernels
    from .estimation.terms import PriorTerm

    reason = _model_reason(model)
    if reason is not None:
        return reason
    reason = _capability_reason(model.parameterization, "pose_basis",
                                ("forward", "__call__", "linearize"), "parameterization",
                                "the compiled estimate reads a PoseBasis, as PoseOffset is")
    if reason is not None:
        return reason
    cap = _kernels.CONSTANTS["TG_LM_MAX_PARAMETERS"]
    if model.num_parameters > cap:
        return f"the model has {model.num_parameters} parameters (compiled estimate: at most {cap})"
    if not (len(model.terms) == 0 or (len(model.terms) == 1
                                      and type(model.terms[0]) is PriorTerm)):
        return ("the model has terms other than one PriorTerm (compiled estimate: none or "
                "one PriorTerm)")
    if model.force_layer.on_failure != "flag":
        return "the force layer raises on a failed solve (compiled estimate: on_failure='flag')"
    return None


def select(model, *, backend: str = "auto", task: str = "model") -> tuple[str, str]:
    """The path ``("compiled" | "torch", reason)`` that ``task`` takes on ``model``.

    Args:
        model: a :class:`~torchgpe.ContactModel`.
        backend: ``"auto"``, ``"compiled"`` or ``"torch"`` (see the module's docstring).
        task: ``"model"`` (the model's values and Jacobian) or ``"estimate"`` (a whole
            Gauss-Newton estimate).

    Raises:
        ValueError: ``backend="compiled"`` where it cannot apply (the message says why),
            or an unknown ``backend`` or ``task``.
    """
    check_backend(backend)
    if task not in ("model", "estimate"):
        raise ValueError(f"task must be 'model' or 'estimate', got {task!r}")
    if backend == "torch":
        return "torch", "backend='torch' was asked for"
    reason = _model_reason(model) if task == "model" else _estimate_reason(model)
    if reason is None:
        return "compiled", "every part of the model has a compiled form"
    if backend == "compiled":
        raise ValueError(f"backend='compiled' cannot run this {task}: {reason}")
    return "torch", reason
