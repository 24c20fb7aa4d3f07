"""Derivatives of the model and of the estimate: the residual Jacobian by forward mode,
the cost's gradient and Hessian, and the implicit derivative of the optimum ``xi*``."""

from __future__ import annotations

import torch
import torch.autograd.forward_ad as fwAD

from .model import ContactModel, ModelOutput

__all__ = ["model_jacobian", "cost_gradient", "cost_hessian", "implicit_estimate"]


_JACOBIAN_METHODS = ("auto", "lean", "forward-ad")


def model_jacobian(model: ContactModel, xi: torch.Tensor, frame_poses: torch.Tensor,
                   gamma: torch.Tensor, *, method: str = "auto",
                   **kwargs) -> tuple[ModelOutput, torch.Tensor]:
    """Residuals and their exact Jacobian ``J = dr/dxi`` (..., R, n_xi) by forward mode.

    Values only: the model's parameters enter detached (differentiate through the model
    itself, or :func:`implicit_estimate`). Two ways, which agree to rounding (tested):

    * ``"lean"``: :meth:`ContactModel.linearize`, all ``n_xi`` directions in one pass of
      closed-form tangents, no dual numbers; the native force backend only.
    * ``"forward-ad"``: forward-mode AD through the model's ``forward``, the ``n_xi``
      tangents riding on a replicated batch (any model; the reference).

    ``"auto"`` (default) takes ``"lean"`` wherever it applies. Returns the output and ``J``.
    """
    if method not in _JACOBIAN_METHODS:
        raise ValueError(f"method must be one of {_JACOBIAN_METHODS}, got {method!r}")
    lean_ok = model.force_layer.solver == "native"
    if method == "lean" and not lean_ok:
        raise ValueError("method='lean' needs the native force backend, the model has "
                         f"{model.force_layer.solver!r}")
    if method != "forward-ad" and lean_ok:
        return model.linearize(xi, frame_poses, gamma, **kwargs)
    n = model.num_parameters
    eye = torch.eye(n, dtype=xi.dtype, device=xi.device)
    xi_rep = xi.detach().unsqueeze(-2).expand(xi.shape[:-1] + (n, n)).contiguous()
    tangent = eye.expand(xi_rep.shape).contiguous()
    fp = frame_poses.unsqueeze(-3)
    g = gamma.unsqueeze(-3)
    init = kwargs.pop("initial_normal", None)
    if init is not None:
        init = init.unsqueeze(-5)
    f0 = kwargs.pop("initial_forces", None)
    if f0 is not None:
        kwargs["initial_forces"] = f0.unsqueeze(-3)
    k = xi.ndim - 1  # position of the tangent dimension in every output
    with fwAD.dual_level():
        # Every tensor enters as a dual number (zero tangents for the constants): in eager
        # PyTorch an op that mixes a dual and a plain tensor takes a slow path, about 0.2 ms
        # each (a peg-in-hole Jacobian call: 30 ms with plain buffers, 17 ms all dual).
        state = {name: _dual(t) for name, t in
                 list(model.named_parameters()) + list(model.named_buffers())}
        out = torch.func.functional_call(
            model, state, (fwAD.make_dual(xi_rep, tangent), _dual(fp), _dual(g)),
            {"initial_normal": init, **kwargs}, strict=False)
        dr = fwAD.unpack_dual(out.residual).tangent
        first = ModelOutput(*(fwAD.unpack_dual(t).primal.select(k, 0) for t in out))
    if dr is None:  # the residuals do not depend on xi
        dr = torch.zeros(out.residual.shape, dtype=xi.dtype, device=xi.device)
    return first, dr.transpose(-1, -2)  # (..., n_tangent, R) -> (..., R, n_xi)


def _dual(t):
    if t is None or not t.is_floating_point():
        return t
    return fwAD.make_dual(t.detach(), torch.zeros_like(t))


def cost_gradient(model: ContactModel, xi, frame_poses, gamma, **kwargs):
    """Exact ``grad_xi`` of the high-level cost, ``J^T r`` (..., n_xi), the output and ``J``.

    Values only, like :func:`model_jacobian`.
    """
    out, J = model_jacobian(model, xi, frame_poses, gamma, **kwargs)
    return (J.transpose(-1, -2) @ out.residual.unsqueeze(-1)).squeeze(-1), out, J


def cost_hessian(model: ContactModel, xi, frame_poses, gamma, step: float = 1e-6):
    """``d^2 cost / d xi^2`` (..., n, n): central differences of the exact gradient.

    All ``2 n`` shifted points are evaluated in one batched call.
    """
    n = xi.shape[-1]
    eye = torch.eye(n, dtype=xi.dtype, device=xi.device)
    shifts = torch.cat((eye, -eye)) * step  # (2n, n)
    pts = xi.detach().unsqueeze(-2) + shifts
    g, _, _ = cost_gradient(model, pts, frame_poses.unsqueeze(-3), gamma.unsqueeze(-3))
    H = (g[..., :n, :] - g[..., n:, :]).transpose(-1, -2) / (2 * step)
    return 0.5 * (H + H.transpose(-1, -2))


class _ImplicitEstimate(torch.autograd.Function):
    """Identity on ``xi*`` whose backward is the implicit derivative of ``grad C(xi*) = 0``.

    ``d xi* / d theta = -H^{-1} d(grad C)/d theta`` for ``theta`` = the readings, the frame
    poses and every parameter of the model that requires grad (geometry vertices and
    ``p``, ...). With ``u = H^{-T} v`` the vector-Jacobian product is
    ``-d/d theta (u . grad_xi C)``, and ``u . grad_xi C`` is the directional derivative of
    ``C`` along ``u``, evaluated as a central difference of two *exact* cost evaluations, so
    that only first-order autograd through the solvers is needed. ``H`` comes from
    :func:`cost_hessian`.
    """

    @staticmethod
    def forward(xi_star, frame_poses, gamma, active, model, step, rebuild, *params):
        return xi_star.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):
        xi_star, frame_poses, gamma, active, model, step, rebuild = inputs[:7]
        ctx.model, ctx.step, ctx.rebuild = model, step, rebuild  # no tensors on ctx
        ctx.save_for_backward(xi_star, frame_poses, gamma, active)

    @staticmethod
    def backward(ctx, v):
        # at a bound: the active coordinates are fixed (their derivative is 0), the free
        # ones solve the reduced system H_ff u_f = v_f (the constrained optimum's IFT)
        xi, frame_poses, gamma, active = ctx.saved_tensors
        model, h = ctx.model, ctx.step
        with torch.no_grad():
            H = cost_hessian(model, xi, frame_poses, gamma, step=h)
            fixed = active.unsqueeze(-1) | active.unsqueeze(-2)
            eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device).expand(H.shape)
            H = torch.where(fixed, eye, H)
            v = torch.where(active, torch.zeros_like(v), v)
            u = torch.linalg.solve(H, v.unsqueeze(-1)).squeeze(-1)
            scale = u.abs().amax(-1, keepdim=True).clamp_min(1e-300)
            pts = xi.unsqueeze(-2) + torch.stack((u, -u), -2) * (h / scale).unsqueeze(-1)
        fp = frame_poses.detach().requires_grad_(ctx.needs_input_grad[1])
        g = gamma.detach().requires_grad_(ctx.needs_input_grad[2])
        wanted = [t for t, need in ((fp, ctx.needs_input_grad[1]), (g, ctx.needs_input_grad[2]))
                  if need]
        # the inputs after ``rebuild``: the parameters that require grad, in order
        source = model if ctx.rebuild is None else ctx.rebuild[0]
        params = [p for p in source.parameters() if p.requires_grad]
        with torch.enable_grad():
            differentiated = model if ctx.rebuild is None else ctx.rebuild[1]()
            out = differentiated(pts, fp.unsqueeze(-3), g.unsqueeze(-3))
            directional = ((out.cost[..., 0] - out.cost[..., 1]) * (scale.squeeze(-1) / (2 * h)))
            grads = torch.autograd.grad(directional.sum(), wanted + params, allow_unused=True)
        grads = [None if gr is None else -gr for gr in grads]
        it = iter(grads)
        d_fp = next(it) if ctx.needs_input_grad[1] else None
        d_g = next(it) if ctx.needs_input_grad[2] else None
        return (None, d_fp, d_g, None, None, None, None) + tuple(it)


def implicit_estimate(model: ContactModel, xi_star, frame_poses, gamma, *, step: float = 1e-7,
                      source: ContactModel | None = None, rebuild=None, active=None):
    """``xi_star`` (value unchanged) carrying the implicit derivative of the optimum.

    Gradients flow to ``frame_poses``, ``gamma`` and the model's parameters that require
    grad, only when any of them does; otherwise ``xi_star`` is returned as is.

    ``step`` (in ``xi`` units) is the finite-difference step of the Hessian and of the
    directional derivative. Both difference *exact* first derivatives, so a small step
    costs little accuracy (rounding about ``1e-16 / step`` relative), and it must stay
    small: on simulated contact data the optimum often has a contact within a relative gap
    of 1e-5 of zero, where the penalties switch on, and a step that crosses that switch
    mixes two Hessians. Measured on 10 MuJoCo peg datasets (``d xi* / d`` geometry scale
    against re-estimation): off by up to 10x at ``step=1e-6``, equal to 2-3 digits at
    1e-7, 1e-8 and 1e-9.

    ``source`` and ``rebuild``: for a model derived from another (a sharpened model,
    :meth:`ContactModel.sharpened`), the model whose parameters the derivative is taken
    for, and a function that builds ``model`` from it differentiably (called in the
    backward); default: ``model`` itself.

    ``active``: an optional (..., n_xi) bool mask of the coordinates at a bound of the
    estimator (a box constraint that binds): they are held fixed, with derivative 0, and
    the others follow the reduced Hessian, as the constrained optimum does.
    """
    params = [p for p in (model if source is None else source).parameters()
              if p.requires_grad]
    if not torch.is_grad_enabled() or not (params or frame_poses.requires_grad
                                          or gamma.requires_grad):
        return xi_star
    pair = None if source is None else (source, rebuild)
    if active is None:
        active = torch.zeros(xi_star.shape, dtype=torch.bool, device=xi_star.device)
    return _ImplicitEstimate.apply(xi_star.detach(), frame_poses, gamma,
                                   active.expand(xi_star.shape), model, step, pair, *params)
