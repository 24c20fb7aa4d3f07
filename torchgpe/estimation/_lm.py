"""Levenberg-Marquardt as a state and a step: the one specification of the estimator.

:meth:`GaussNewtonEstimator.solve` drives :func:`step` on the PyTorch path. The compiled
estimator (``tg_lm_solve`` in ``_model_kernel.c``) implements the same functions in C,
named alike and in the same order: ``normal_equations``, ``stop_and_drop``,
``candidate_steps``, then the model at the trials, then ``complete_step``. Its constants
come from ``_ckernels.h`` on both paths. The tests run both on the same problems and
compare iterations, estimates and costs (to 1e-9).

Shapes: ``xi (..., S, n)`` (S starts per problem), every per-start quantity ``(..., S)``,
the damping candidates ``(C,)``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch

from .. import _kernels
from .model import ModelOutput

LAMBDA_MIN = _kernels.CONSTANTS["TG_LM_LAMBDA_MIN"]
LAMBDA_MAX = _kernels.CONSTANTS["TG_LM_LAMBDA_MAX"]
MIN_SHRINK = _kernels.CONSTANTS["TG_LM_MIN_SHRINK"]
DROP_MARGIN = _kernels.CONSTANTS["TG_LM_DROP_MARGIN"]
RIDGE = _kernels.CONSTANTS["TG_LM_RIDGE"]


class Options(NamedTuple):
    """The estimator's settings the iteration reads (see :class:`GaussNewtonEstimator`)."""

    tol: float
    step_tol: float
    factors: torch.Tensor  # (C,) float64 damping candidates, relative to lam
    max_step: torch.Tensor | None
    lower: torch.Tensor | None
    upper: torch.Tensor | None
    drop_starts: bool
    target: torch.Tensor | None = None  # (..., 1) per problem: see stop_and_drop


class State(NamedTuple):
    """Per start: the iterate, the model there and its Jacobian, the damping ``lam`` and
    its growth factor ``nu`` (Nielsen), the done and dropped masks, the iterations."""

    xi: torch.Tensor
    out: ModelOutput
    J: torch.Tensor
    lam: torch.Tensor
    nu: torch.Tensor
    done: torch.Tensor
    dropped: torch.Tensor
    iterations: torch.Tensor


class NormalEquations(NamedTuple):
    """``J^T J``, ``J^T r`` (float64), the damping's scale ``D = diag(J^T J)`` and the most
    the Gauss-Newton model can still gain, ``1/2 g^T (J^T J)^-1 g``."""

    JtJ: torch.Tensor
    Jtr: torch.Tensor
    D: torch.Tensor
    gain: torch.Tensor


def init(xi: torch.Tensor, out: ModelOutput, J: torch.Tensor, damping: float) -> State:
    """The state at the starts ``xi`` with the model's output and Jacobian there."""
    lam = torch.full(xi.shape[:-1], damping, dtype=xi.dtype, device=xi.device)
    done = torch.zeros(xi.shape[:-1], dtype=torch.bool, device=xi.device)
    return State(xi, out, J, lam, torch.full_like(lam, 2.0), done, torch.zeros_like(done),
                 torch.zeros(xi.shape[:-1], dtype=torch.int64, device=xi.device))


def normal_equations(state: State, opts: "Options | None" = None) -> NormalEquations:
    """In float64 whatever the model's dtype: ``J^T J`` squares the condition number of
    ``J``, whose columns mix units (N/m and N/rad). The gain is over the coordinates that
    the bounds do not hold (at a bound, with the descent direction out of the box): what
    a projected step can still gain."""
    f64 = torch.float64
    J64, r64 = state.J.to(f64), state.out.residual.to(f64)
    JtJ = J64.transpose(-1, -2) @ J64
    Jtr = (J64.transpose(-1, -2) @ r64.unsqueeze(-1)).squeeze(-1)
    D = JtJ.diagonal(dim1=-2, dim2=-1).clamp_min(1e-30)
    A, g = _free(JtJ + RIDGE * torch.diag_embed(D), Jtr, _held(state.xi, Jtr, opts))
    gn = torch.linalg.lstsq(A, g.unsqueeze(-1)).solution
    gain = (0.5 * (g * gn.squeeze(-1)).sum(-1)).to(state.xi.dtype)
    return NormalEquations(JtJ, Jtr, D, gain)


def _held(xi, Jtr, opts) -> torch.Tensor | None:
    """(..., S, n) the coordinates a bound holds: at it, with the descent direction
    ``-J^T r`` out of the box (the projected LM solves on the others only); None without
    bounds."""
    if opts is None or opts.lower is None:
        return None
    x, f64 = xi.to(torch.float64), torch.float64
    return ((x <= opts.lower.to(f64)) & (Jtr > 0)) | ((x >= opts.upper.to(f64)) & (Jtr < 0))


def _free(A, g, held):
    """``(A, g)`` with the held coordinates' rows and columns those of the identity and
    their right-hand side 0 (their step is 0)."""
    if held is None:
        return A, g
    while held.ndim < g.ndim:
        held = held.unsqueeze(-2)
    pair = held.unsqueeze(-1) | held.unsqueeze(-2)
    eye = torch.eye(g.shape[-1], dtype=A.dtype, device=A.device).expand(A.shape)
    return torch.where(pair, eye, A), torch.where(held, torch.zeros_like(g), g)


def stop_and_drop(state: State, ne: NormalEquations, opts: Options) -> State:
    """A start is done once its Gauss-Newton model can gain at most ``tol`` relative; with
    ``drop_starts``, one whose cost less all it can still gain is above a converged start's
    cost cannot win, and is dropped. A start whose contact features did not all converge
    has an untrusted cost: it may not stop, win or be dropped on it. With a ``target`` (per
    problem), a start whose cost less all it can still gain is above it is dropped too:
    it cannot reach it (a sharpening stage that cannot pay)."""
    out = state.out
    done = state.done | ((ne.gain <= opts.tol * out.cost) & out.converged)
    dropped = state.dropped
    if opts.target is not None:
        short = ~done & out.converged & (out.cost - ne.gain > opts.target)
        dropped, done = dropped | short, done | short
    xi = state.xi
    if opts.drop_starts and xi.ndim >= 2 and xi.shape[-2] > 1:
        conv_cost = torch.where(done & ~dropped, out.trusted_cost,
                                torch.full_like(out.cost, float("inf")))
        best = conv_cost.amin(-1, keepdim=True)
        hopeless = ~done & out.converged & (out.cost - ne.gain > best * (1 + DROP_MARGIN))
        dropped = dropped | hopeless
        done = done | hopeless
    return state._replace(done=done, dropped=dropped)


def candidate_steps(state: State, ne: NormalEquations, opts: Options) -> torch.Tensor:
    """One damped step per candidate damping ``lam * factor`` (..., S, C, n), zero for a
    done start, shortened to the box trust region ``max_step`` and projected onto the
    bounds."""
    f64 = torch.float64
    n = state.xi.shape[-1]
    eye = torch.eye(n, dtype=f64, device=state.xi.device)
    lam_c = state.lam.to(f64).unsqueeze(-1) * opts.factors  # (..., S, C)
    A = (ne.JtJ.unsqueeze(-3) + lam_c[..., None, None] * torch.diag_embed(ne.D).unsqueeze(-3)
         + (RIDGE * ne.D.amax(-1))[..., None, None, None] * eye)
    held = _held(state.xi, ne.Jtr, opts)
    A, g = _free(A, ne.Jtr.unsqueeze(-2).expand(A.shape[:-1]),
                 None if held is None else held.unsqueeze(-2))
    step = -torch.linalg.solve(A, g.unsqueeze(-1)).squeeze(-1)
    step = step.to(state.xi.dtype)
    step = torch.where(state.done[..., None, None], torch.zeros_like(step), step)
    if opts.max_step is not None:  # a trust region on top of the damping
        ratio = (step.abs() / opts.max_step).amax(-1, keepdim=True)
        step = step / ratio.clamp_min(1.0)
    xc = state.xi.unsqueeze(-2)
    if opts.lower is not None:
        step = (xc + step).clamp(opts.lower, opts.upper) - xc
    return step


def complete_step(state: State, ne: NormalEquations, step: torch.Tensor, trial: ModelOutput,
                  J_trial: torch.Tensor, opts: Options) -> State:
    """Take the best accepted candidate per start (lower trusted cost, converged), update
    the damping (Nielsen: shrink by up to 3 after a good step; after a rejection of all,
    grow past the largest candidate by a doubling factor) and the stopping tests (a small
    decrease, a tiny step, a saturated damping)."""
    xi, out, lam, nu, done = state.xi, state.out, state.lam, state.nu, state.done
    cdim = xi.ndim - 1  # the candidates' dimension in every (..., S, C, ...) tensor
    Jtr, JtJ = ne.Jtr.to(xi.dtype), ne.JtJ.to(xi.dtype)
    active = (~done).unsqueeze(-1).expand(step.shape[:-1])
    predicted = -(step * Jtr.unsqueeze(-2)).sum(-1) - 0.5 * (
        step * (step @ JtJ)).sum(-1)  # (..., S, C)
    actual = out.trusted_cost.unsqueeze(-1) - trial.cost
    ok = (actual > 0) & active & torch.isfinite(trial.cost) & trial.converged
    pick = torch.where(ok, trial.cost, torch.full_like(trial.cost, float("inf"))
                       ).argmin(-1, keepdim=True)  # (..., S, 1)

    def chosen(t):  # (..., S, C, *tail) -> (..., S, *tail): the best candidate
        idx = pick.reshape(pick.shape + (1,) * (t.ndim - pick.ndim))
        return t.gather(cdim, idx.expand(t.shape[:cdim] + (1,) + t.shape[cdim + 1:])
                        ).squeeze(cdim)

    accept = ok.any(-1)
    step, predicted, actual = chosen(step), chosen(predicted), chosen(actual)
    trial = ModelOutput(*(chosen(t) for t in trial))
    J_trial = chosen(J_trial)
    lam_c = lam.to(torch.float64).unsqueeze(-1) * opts.factors
    lam_pick = chosen(lam_c).to(lam.dtype)
    rho = actual / predicted.clamp_min(1e-300)
    shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=MIN_SHRINK)
    max_factor = float(opts.factors.max())
    lam = torch.where(accept, lam_pick * shrink, torch.where(done, lam, lam * max_factor * nu))
    nu = torch.where(accept, torch.full_like(nu, 2.0), torch.where(done, nu, 2 * nu))
    lam = lam.clamp(LAMBDA_MIN, LAMBDA_MAX)
    small_decrease = accept & (actual <= opts.tol * out.cost)
    tiny_step = step.abs().amax(-1) <= opts.step_tol
    xi = torch.where(accept.unsqueeze(-1), xi + step, xi)
    out = ModelOutput(*(torch.where(_expand(accept, a), b, a) for a, b in zip(out, trial)))
    J = torch.where(accept[..., None, None], J_trial, state.J)
    iterations = state.iterations + (~done).to(torch.int64)
    done = done | small_decrease | tiny_step | (lam >= LAMBDA_MAX)
    return State(xi, out, J, lam, nu, done, state.dropped, iterations)


def step(state: State, evaluate: Callable, opts: Options) -> State:
    """One iteration: ``evaluate(xi_trials (..., S, C, n), out_c, J_c, active (..., S, C))``
    returns the model and Jacobian at the trials (``out_c``, ``J_c`` where not active)."""
    ne = normal_equations(state, opts)
    state = stop_and_drop(state, ne, opts)
    steps = candidate_steps(state, ne, opts)
    xi, out, J = state.xi, state.out, state.J
    cdim, C = xi.ndim - 1, steps.shape[-2]
    out_c = ModelOutput(*(t.unsqueeze(cdim).expand(t.shape[:cdim] + (C,) + t.shape[cdim:])
                          for t in out))
    J_c = J.unsqueeze(cdim).expand(J.shape[:cdim] + (C,) + J.shape[cdim:])
    active = (~state.done).unsqueeze(-1).expand(steps.shape[:-1])
    trial, J_trial = evaluate(xi.unsqueeze(-2) + steps, out_c, J_c, active)
    return complete_step(state, ne, steps, trial, J_trial, opts)


def _expand(mask, t):
    return mask.reshape(mask.shape + (1,) * (t.ndim - mask.ndim))
