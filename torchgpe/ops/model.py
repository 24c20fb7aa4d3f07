"""The compiled contact model and estimator as ops: ``torchgpe::model_linearize`` and
``torchgpe::lm_solve`` (``estimation/_model_kernel.c``, ``tg_model_linearize`` and
``tg_lm_solve``).

A contact model reaches them as a :class:`CompiledModel` (its bodies, force layer and
penalties as float64 tensors and numbers, built from the model at each call by
``estimation/model.py``), and a sensor's readings as :class:`Steps`. The ops fill the C
structures (``tg_model_t``, ``tg_steps_t`` and the outputs, declared in ``_ckernels.h``)
from them, so that the domain code passes tensors and named settings only.
"""

from __future__ import annotations

import ctypes
from typing import NamedTuple

import torch

from .. import _kernels
from ._library import c_doubles, check_workspace, define, eager, ptr

__all__ = ["CompiledModel", "LMOptions", "Steps", "lm_solve", "model_linearize"]


class CompiledModel(NamedTuple):
    """A contact model as the compiled kernels take it (``tg_model_t``), float64 on the CPU.

    The held object's ``m_i`` pieces (centred vertices ``V_i (m_i, n_i, 3)``, exponents
    ``p_i (m_i,)``, centres ``c_i (m_i, 3)``), the environment's (``V_j``, ``p_j``, ``c_j``)
    posed by ``pose_j (7,)``; ``piece_j (T, m')`` the environment piece of each slot and
    step of a culled model, or None; the readings' ``whitener (n, n)`` or None; the force
    layer's ``cone_inverse (3m,)``, ``regularization``, ``smoothing``, ``tau_rel``,
    ``max_newton`` and ``warm_budget``; the penalties ``k1``, ``k2`` and the ``horizon``;
    ``deg2`` the squared centre distance of a degenerate pair; ``num_readings`` per step;
    and the growth distance's and the SOCP's constants."""

    V_i: torch.Tensor
    p_i: torch.Tensor
    c_i: torch.Tensor
    pose_j: torch.Tensor
    V_j: torch.Tensor
    p_j: torch.Tensor
    c_j: torch.Tensor
    piece_j: torch.Tensor | None
    whitener: torch.Tensor | None
    cone_inverse: torch.Tensor
    num_readings: int
    deg2: float
    regularization: float
    smoothing: float
    tau_rel: float
    max_newton: int
    warm_budget: int
    k1: float
    k2: float
    horizon: float
    gd_params: list
    socp_tolerances: list

    @property
    def num_slots(self) -> tuple:
        """``(m_i, m_j)``: object pieces, and environment slots per step."""
        return self.V_i.shape[0], (self.V_j.shape[0] if self.piece_j is None
                                   else self.piece_j.shape[1])


class Steps(NamedTuple):
    """What the sensor reads at each of ``N`` steps (``tg_steps_t``): ``reading = readout
    (wrench at wrench_pose)``; ``wrench_pose (N, 7)``, ``readout (N, n, 6)`` or None (the
    wrench itself), ``feature_pose (N, 7)`` or None (contact features in the world), and
    the ``readings (N, n)``."""

    wrench_pose: torch.Tensor
    readout: torch.Tensor | None
    feature_pose: torch.Tensor | None
    readings: torch.Tensor


class LMOptions(NamedTuple):
    """A :class:`~torchgpe.PoseOffset` and the estimator's settings (``tg_lm_options_t``):
    ``nominal (7,)``, ``basis (6, n)``; the damping ``factors``; ``max_step``, ``lower``,
    ``upper`` (n,) or None; one prior term's ``prior_mean (P, n)`` and
    ``prior_sqrt_precision (n, n)``, or None; ``target (P,)`` or None (a start stops once
    its Gauss-Newton model cannot reach it)."""

    nominal: torch.Tensor
    basis: torch.Tensor
    max_iterations: int
    tol: float
    step_tol: float
    damping: float
    factors: torch.Tensor
    max_step: torch.Tensor | None
    lower: torch.Tensor | None
    upper: torch.Tensor | None
    drop_starts: bool
    prior_mean: torch.Tensor | None
    prior_sqrt_precision: torch.Tensor | None
    target: torch.Tensor | None


_MODEL = ("Tensor V_i, Tensor p_i, Tensor c_i, Tensor pose_j, Tensor V_j, Tensor p_j, "
          "Tensor c_j, Tensor? piece_j, Tensor? whitener, Tensor cone_inverse, "
          "int num_readings, float deg2, float regularization, float smoothing, "
          "float tau_rel, int max_newton, int warm_budget, float k1, float k2, "
          "float horizon, float[] gd_params, float[] socp_tolerances")
_STEPS = "Tensor wrench_pose, Tensor? readout, Tensor? feature_pose, Tensor readings"
_OPTIONS = ("Tensor nominal, Tensor basis, int max_iterations, float tol, float step_tol, "
            "float damping, Tensor factors, Tensor? max_step, Tensor? lower, Tensor? upper, "
            "bool drop_starts, Tensor? prior_mean, Tensor? prior_sqrt_precision, "
            "Tensor? target")
MODEL_LINEARIZE = define(f"model_linearize({_MODEL}, {_STEPS}, Tensor X, Tensor dX, "
                         "Tensor? x0, Tensor? f0, int E, int T) -> (Tensor, Tensor, Tensor, "
                         "Tensor, Tensor, Tensor, Tensor, Tensor)")
LM_SOLVE = define(f"lm_solve({_MODEL}, {_STEPS}, {_OPTIONS}, Tensor frames, Tensor xi, "
                  "int P, int S, int T, bool return_jacobian) -> (Tensor, Tensor, Tensor, "
                  "Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)")


def _c(t):
    return None if t is None else t.contiguous()


def _model_struct(model: CompiledModel):
    """``tg_model_t`` for ``model``, and the contiguous tensors it points into."""
    keep = [_c(t) for t in model[:10]]
    V_i, p_i, c_i, pose_j, V_j, p_j, c_j, piece_j, whitener, cone_inverse = keep
    m_i, m_j = model.num_slots
    struct = _kernels.STRUCTS["tg_model_t"](
        nthreads=torch.get_num_threads(), gd_params=ctypes.addressof(
            c_doubles(tuple(model.gd_params))),
        m_i=m_i, n_i=V_i.shape[1], V_i=V_i.data_ptr(), p_i=p_i.data_ptr(), c_i=c_i.data_ptr(),
        pose_j=pose_j.data_ptr(), m_j=m_j, n_j=V_j.shape[1], V_j=V_j.data_ptr(),
        p_j=p_j.data_ptr(), c_j=c_j.data_ptr(), deg2=model.deg2, piece_j=ptr(piece_j),
        num_readings=model.num_readings, whitener=ptr(whitener),
        cone_inverse=cone_inverse.data_ptr(), regularization=model.regularization,
        smoothing=model.smoothing, tau_rel=model.tau_rel, max_newton=model.max_newton,
        warm_budget=model.warm_budget,
        socp_tols=ctypes.addressof(c_doubles(tuple(model.socp_tolerances))), k1=model.k1,
        k2=model.k2, horizon=model.horizon)
    return struct, keep


def _steps_struct(steps: Steps):
    keep = [_c(t) for t in steps]
    return _kernels.STRUCTS["tg_steps_t"](*(ptr(t) for t in keep)), keep


def _sizes(model: CompiledModel, steps: Steps, T: int) -> tuple:
    """``(m, n, R)``: contact slots, readings per step, residual rows of ``T`` steps."""
    m_i, m_j = model.num_slots
    m, n = m_i * m_j, steps.readings.shape[-1]
    return m, n, T * (n + m)


def _linearize_args(args):
    """The schema's flat arguments of :data:`MODEL_LINEARIZE` as ``(model, steps, X, dX,
    x0, f0, E, T)``."""
    return (CompiledModel(*args[:22]), Steps(*args[22:26])) + tuple(args[26:])


def _linearize_outputs(model, steps, X, dX, x0, f0, E, T):
    m, n, R = _sizes(model, steps, T)
    N, k, new = X.shape[0], dX.shape[1], X.new_empty
    return (new(E, R), new(E, R, k), new(N, 3 * m), new(N, n), new(N, m), new(N * m, 3),
            new(N * m, dtype=torch.int64), new(N, dtype=torch.int64))


def _model_linearize_cpu(*args):
    model, steps, X, dX, x0, f0, E, T = _linearize_args(args)
    outs = _linearize_outputs(model, steps, X, dX, x0, f0, E, T)
    m_struct, _k1 = _model_struct(model)
    s_struct, _k2 = _steps_struct(steps)
    X, dX, x0, f0 = _c(X), _c(dX), _c(x0), _c(f0)
    out = _kernels.STRUCTS["tg_model_out_t"](*(t.data_ptr() for t in outs))
    _kernels.calls["model_linearize"] += 1
    rc = _kernels.library().tg_model_linearize(
        ctypes.byref(m_struct), E, T, dX.shape[1], X.data_ptr(), dX.data_ptr(), ptr(x0),
        ctypes.byref(s_struct), ptr(f0), ctypes.byref(out))
    check_workspace(rc < 0, "the compiled model")
    return outs


torch.library.impl(MODEL_LINEARIZE, "CPU", _model_linearize_cpu)


@torch.library.register_fake(MODEL_LINEARIZE)
def _model_linearize_fake(*args):
    return _linearize_outputs(*_linearize_args(args))


def model_linearize(model: CompiledModel, steps: Steps, X, dX, x0, f0, E: int, T: int):
    """``torch.ops.torchgpe.model_linearize``: ``ContactModel.linearize`` at object poses
    ``X (N, 7)``, ``N = E T``, with tangents ``dX (N, k, 7)`` (``k`` may be 0); ``x0 (N m,
    3)`` initial normals and ``f0 (N, 3m)`` initial forces, or None. Returns ``(residual
    (E, R), jacobian (E, R, k), forces (N, 3m), predictions (N, n), gaps (N, m), normals
    (N m, 3), gd_status (N m,), force_status (N,))``, ``R = T (n + m)``."""
    args = (*model, *steps, X, dX, x0, f0, int(E), int(T))
    return _model_linearize_cpu(*args) if eager(X) else \
        torch.ops.torchgpe.model_linearize.default(*args)


def _lm_args(args):
    """The schema's flat arguments of :data:`LM_SOLVE` as ``(model, steps, options,
    frames, xi, P, S, T, return_jacobian)``."""
    return (CompiledModel(*args[:22]), Steps(*args[22:26]),
            LMOptions(*args[26:40])) + tuple(args[40:])


def _lm_outputs(model, steps, options, frames, xi, P, S, T, return_jacobian):
    m, nr, R = _sizes(model, steps, T)
    (E, n), new = xi.shape, xi.new_empty
    return (new(E, n), new(E, R), new(E), new(E, T, 3 * m), new(E, T, nr), new(E, T, m),
            new(E, T, m, 3), new(E, R, n) if return_jacobian else new(0),
            new(E, dtype=torch.int64), new(E, dtype=torch.int64), new(E, dtype=torch.int64))


def _size(t) -> int:
    return 0 if t is None else t.numel()


def _lm_solve_cpu(*args):
    model, steps, options, frames, xi, P, S, T, return_jacobian = _lm_args(args)
    outs = _lm_outputs(model, steps, options, frames, xi, P, S, T, return_jacobian)
    xi_out, res, cost, forces, pred, gaps, normals, J, conv, iters, done = outs
    xi_out.copy_(xi)
    m_struct, _k1 = _model_struct(model)
    s_struct, _k2 = _steps_struct(steps)
    o = LMOptions(*(_c(t) if isinstance(t, torch.Tensor) else t for t in options))
    n = xi.shape[-1]
    c_options = _kernels.STRUCTS["tg_lm_options_t"](
        num_parameters=n, nominal=o.nominal.data_ptr(), basis=o.basis.data_ptr(),
        nominal_size=o.nominal.numel(), basis_size=o.basis.numel(),
        max_iterations=o.max_iterations, tol=o.tol, step_tol=o.step_tol, damping=o.damping,
        num_factors=o.factors.numel(), factors=o.factors.data_ptr(), max_step=ptr(o.max_step),
        lower=ptr(o.lower), upper=ptr(o.upper), max_step_size=_size(o.max_step),
        lower_size=_size(o.lower), upper_size=_size(o.upper), drop_starts=int(o.drop_starts),
        prior_mean=ptr(o.prior_mean), prior_sqrt_precision=ptr(o.prior_sqrt_precision),
        prior_mean_size=_size(o.prior_mean),
        prior_sqrt_precision_size=_size(o.prior_sqrt_precision), target=ptr(o.target),
        target_size=_size(o.target))
    out = _kernels.STRUCTS["tg_lm_out_t"](*(ptr(t) for t in (
        res, cost, forces, pred, gaps, normals, J if return_jacobian else None, conv, iters,
        done)))
    frames = _c(frames)
    _kernels.calls["lm_solve"] += 1
    rc = _kernels.library().tg_lm_solve(ctypes.byref(m_struct), ctypes.byref(c_options), P,
                                        S, T, frames.data_ptr(), ctypes.byref(s_struct),
                                        xi_out.data_ptr(), ctypes.byref(out))
    if rc == _kernels.CONSTANTS["TG_LM_BAD_SIZE"]:
        raise ValueError(
            f"the compiled estimator's buffers disagree with its {n} parameters: nominal "
            f"{_size(o.nominal)}, basis {tuple(o.basis.shape)}, max_step "
            f"{_size(o.max_step)}, bounds {_size(o.lower)} and {_size(o.upper)}, prior mean "
            f"{_size(o.prior_mean)}, target {_size(o.target)} (expected 7, (6, {n}), {n} or "
            f"0 each, {P * n} or 0, {P} or 0)")
    check_workspace(rc != 0, "the compiled estimator")
    return outs


torch.library.impl(LM_SOLVE, "CPU", _lm_solve_cpu)


@torch.library.register_fake(LM_SOLVE)
def _lm_solve_fake(*args):
    return _lm_outputs(*_lm_args(args))


def lm_solve(model: CompiledModel, steps: Steps, options: LMOptions, frames, xi, P: int,
             S: int, T: int, return_jacobian: bool):
    """``torch.ops.torchgpe.lm_solve``: ``GaussNewtonEstimator.solve`` for ``P`` problems
    of ``S`` starts ``xi (P S, n)``, holding frames ``frames (P, T, 7)``. Returns ``(xi,
    residual (E, R), cost (E,), forces (E, T, 3m), predictions (E, T, n), gaps (E, T, m),
    normals (E, T, m, 3), jacobian (E, R, n) or empty, converged, iterations, done (E,))``,
    ``E = P S``."""
    args = (*model, *steps, *options, frames, xi, int(P), int(S), int(T), bool(return_jacobian))
    return _lm_solve_cpu(*args) if eager(xi) else torch.ops.torchgpe.lm_solve.default(*args)
