"""Input checks shared by the public API, and the one table of per-dtype tolerances.

Every public function validates at its boundary and raises a ``ValueError`` that names the
offending argument, so that kernels can assume well-formed, fixed-rank input.
"""

from __future__ import annotations

import torch

__all__ = ["TOLERANCES", "check_float_tensor", "check_same_dtype_device", "tolerance",
           "all_true"]

#: Per-dtype numerical settings, the single place where they live.
#:
#: ``residual``: growth-distance Newton stops when ``||F|| <= residual`` (F has unit scale).
#: ``step``: a full Newton step shorter than this, at a residual within 50x ``residual``,
#: also counts as converged (the MINPACK ``xtol`` test, for ill-conditioned sharp bodies).
#: ``degenerate``: relative size below which centre distances count as coincident.
TOLERANCES: dict[torch.dtype, dict[str, float]] = {
    torch.float32: {"residual": 2e-5, "step": 3e-6, "degenerate": 1e-6},
    torch.float64: {"residual": 1e-12, "step": 1e-13, "degenerate": 1e-13},
}


def tolerance(dtype: torch.dtype, key: str) -> float:
    """Look up ``key`` of :data:`TOLERANCES` for ``dtype``."""
    return TOLERANCES[dtype][key]


def scale(x: torch.Tensor, c: float) -> torch.Tensor:
    """``c * x`` as ``x + (c - 1) x``.

    Under forward-mode AD an op between a dual tensor and a python scalar (or any tensor
    without a tangent) takes a slow path in eager PyTorch, about 0.2 ms each; this form
    stays on the fast one. It rounds like ``c * x`` up to an ulp.
    """
    return torch.add(x, x, alpha=float(c) - 1.0)


def all_true(condition: torch.Tensor) -> bool:
    """``bool(condition.all())``, or True where values cannot be inspected (under vmap).

    Value checks are then skipped: torch.func.vmap forbids data-dependent control flow,
    and the same checks ran (or will run) on the unbatched call. They are skipped under
    ``torch.compile`` too, so that a graph does not break on them: a compiled function
    raises the errors of eager mode only where the kernels check their inputs themselves
    (the growth distance's poses and bodies).
    """
    if torch.compiler.is_compiling():
        return True
    try:
        return bool(condition.all())
    except RuntimeError as err:
        if "vmap" in str(err):
            return True
        raise


def check_float_tensor(name: str, value, *, last_dims: tuple[int | None, ...] | None = None,
                       min_ndim: int | None = None, finite: bool = True) -> torch.Tensor:
    """Return ``value`` as a tensor after checking type, dtype, finiteness and trailing shape.

    Args:
        name: argument name used in error messages.
        value: a ``torch.Tensor`` (anything else is rejected: we never guess a dtype).
        last_dims: required trailing dimensions; ``None`` entries match any size.
        min_ndim: minimum number of dimensions.
        finite: reject NaN and inf (``False``: where ``inf`` is a legal value).
    """
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in TOLERANCES:
        raise ValueError(
            f"{name} must have dtype torch.float32 or torch.float64, got {value.dtype}")
    if last_dims is not None:
        k = len(last_dims)
        shape = tuple(value.shape)
        ok = len(shape) >= k and all(
            want is None or got == want for want, got in zip(last_dims, shape[len(shape) - k:]))
        if not ok:
            want = "(..., " + ", ".join("*" if d is None else str(d) for d in last_dims) + ")"
            raise ValueError(f"{name} must have shape {want}, got {shape}")
    if min_ndim is not None and value.ndim < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimensions, got shape "
                         f"{tuple(value.shape)}")
    if finite and not all_true(torch.isfinite(value)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return value


def check_same_dtype_device(ref_name: str, ref: torch.Tensor, /, **others: torch.Tensor):
    """Raise if any of ``others`` differs from ``ref`` in dtype or device."""
    for name, t in others.items():
        if t.dtype != ref.dtype:
            raise ValueError(
                f"{name} has dtype {t.dtype} but {ref_name} has dtype {ref.dtype}; "
                "convert one of them (e.g. geometry.to(torch.float64))")
        if t.device != ref.device:
            raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def check_int(name: str, value, minimum: int = 1) -> int:
    """``value`` as an int, or a ``ValueError`` naming ``name`` (NaN, inf, non-integral or
    below ``minimum`` included)."""
    try:
        ok = int(value) == value and value >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        word = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {word}, got {value!r}")
    return int(value)


def broadcast_batch(**shapes) -> torch.Size:
    """The broadcast of named batch shapes, or a ``ValueError`` naming them all."""
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError:
        names = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
        raise ValueError(f"batch shapes do not broadcast: {names}") from None


def check_quaternions(name: str, poses: torch.Tensor) -> None:
    """``ValueError`` naming ``name`` where a pose's quaternion (entries 3:7) is zero."""
    if not all_true(poses[..., 3:].detach().abs().amax(-1) > 0):
        raise ValueError(f"{name} has a zero quaternion (entries 3:7 must be nonzero)")


def as_tensor(x):
    """A numpy array as a tensor of its own dtype, and a (nested) list or tuple of numbers
    as a float64 tensor (anything else unchanged), so that the checks that follow treat
    numpy, list and torch inputs alike and name a wrong type."""
    if type(x).__module__ == "numpy" and hasattr(x, "__array__"):
        return torch.as_tensor(x)
    if isinstance(x, (list, tuple)) and _numbers_only(x):
        try:
            return torch.tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):  # (ragged)
            return x
    return x


def _numbers_only(x) -> bool:
    """Whether a (nested) list or tuple holds Python numbers only."""
    if isinstance(x, (list, tuple)):
        return all(_numbers_only(v) for v in x)
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def numbers_tensor(name: str, value, dtype=torch.float64) -> torch.Tensor:
    """A tensor, numpy array, list or number as a ``dtype`` tensor, or a ``TypeError``
    naming ``name``."""
    value = as_tensor(value)
    try:
        return torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"{name} must be a tensor, array, list or number, got "
                        f"{type(value).__name__}") from None
