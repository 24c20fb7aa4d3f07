"""Which path a model's computation takes: the one place that decides it.

Two paths compute the same numbers:

- ``"compiled"``: torchgpe's C kernels (built at install time, see ``_kernels.py``). The
  contact model's values and Jacobian (:meth:`ContactModel.linearize`, and its values-only
  forward) are one call, and so is the whole Gauss-Newton estimate. It covers the
  built-in parts: a float64 CPU model with a :class:`~torchgpe.WristForceTorqueSensor`,
  :class:`~torchgpe.JointTorqueSensor` or
  :class:`~torchgpe.estimation.LinkContactJointTorqueSensor`, the native force layer and,
  for the estimate, a :class:`~torchgpe.PoseOffset` (any basis, ``PlanarGraspOffset``
  included) with at most one :class:`~torchgpe.PriorTerm`.
- ``"torch"``: PyTorch operations, for everything else: other devices and dtypes,
  user-defined sensors and parameterizations (the Protocols), autograd through the model.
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


def _builtin(obj, classes, methods) -> bool:
    """Whether ``obj`` is one of ``classes`` (a subclass included) that keeps their
    computation: none of the ``methods`` the compiled path replaces is overridden."""
    for cls in classes:
        if isinstance(obj, cls):
            return all(getattr(type(obj), name) is getattr(cls, name) for name in methods)
    return False


def _model_reason(model) -> str | None:
    """Why the compiled model cannot evaluate ``model``, or None."""
    from . import _kernels
    from .estimation.sensors import (JointTorqueSensor, LinkContactJointTorqueSensor,
                                     WristForceTorqueSensor)

    if not _kernels.available():
        return f"the compiled kernels are not available ({_kernels.unavailable_reason()})"
    if model.environment_pose.device.type != "cpu":
        return f"the model is on {model.environment_pose.device} (compiled: CPU only)"
    if model.dtype != torch.float64:
        return f"the model is {model.dtype} (compiled: float64 only)"
    sensors = (WristForceTorqueSensor, JointTorqueSensor, LinkContactJointTorqueSensor)
    if not _builtin(model.sensor, sensors, ("forward", "linearize", "readout", "frame_pose")):
        return (f"the sensor is a {type(model.sensor).__name__}; the compiled path reads "
                f"the built-in sensors ({', '.join(c.__name__ for c in sensors)}) whose "
                "forward, linearize, readout and frame_pose are not overridden")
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
    from .estimation.parameterization import PoseOffset
    from .estimation.terms import PriorTerm

    reason = _model_reason(model)
    if reason is not None:
        return reason
    param = model.parameterization
    if not _builtin(param, (PoseOffset,), ("forward", "linearize")):
        return (f"the parameterization is a {type(param).__name__}; the compiled estimate "
                "takes a PoseOffset (PlanarGraspOffset included) whose forward and "
                "linearize are not overridden")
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
