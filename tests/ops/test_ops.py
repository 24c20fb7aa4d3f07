"""torchgpe.ops: every compiled kernel registered as a torch.library op (schema, fake
kernel, autograd), checked as the anchors check theirs (torch.library.opcheck), and the
public layers captured by torch.compile in one graph with eager's values and gradients."""

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels, ops
from torchgpe.contact.growth_distance import _params, _raw_body
from torchgpe.forces._native import _TOLERANCES
from _helpers import make_generator, random_pose

F64 = torch.float64
needs_kernels = pytest.mark.skipif(not _kernels.available(), reason="kernels disabled")


def _bodies():
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0, learnable=True).to(F64)
    hexa = tg.SupportGeometry.prism(6, 0.04, 0.03, p=12.0).to(F64)
    hole = tg.SupportCompound([tg.SupportGeometry.box([0.02, 0.1, 0.05], p=16.0).to(F64),
                               tg.SupportGeometry.box([0.1, 0.02, 0.05], p=16.0).to(F64)])
    return box, hexa, hole


def _pairs_args(geom_i, geom_j, pose_i, pose_j, out_shape, requires_grad):
    V_i, o_i, p_i, c_i, _, _ = _raw_body(geom_i)
    V_j, o_j, p_j, c_j, _, _ = _raw_body(geom_j)
    V_i, p_i, V_j, p_j = (t.detach().clone().requires_grad_(requires_grad)
                          for t in (V_i, p_i, V_j, p_j))
    pose_i, pose_j = (t.detach().clone().requires_grad_(requires_grad) for t in (pose_i, pose_j))
    return (pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, None, list(out_shape),
            1e-9, _params(F64, 50, 1e-10))


def _samples():
    gen = make_generator(3)
    box, hexa, hole = _bodies()
    pi = random_pose((4,), gen, scale=0.1)
    pj = random_pose((1,), gen, scale=0.1)
    return [_pairs_args(box, hexa, pi, pj, (4,), rg) for rg in (False, True)] + \
        [_pairs_args(box, hole, pi, pj, (4, 2), rg) for rg in (False, True)]


def test_every_op_is_declared_in_one_namespace():
    assert sorted(ops.OPS) == ["torchgpe::gd_pairs", "torchgpe::gd_pairs_vjp",
                               "torchgpe::gd_posed", "torchgpe::gd_solve",
                               "torchgpe::lm_solve", "torchgpe::model_linearize",
                               "torchgpe::socp_sensitivity", "torchgpe::socp_solve"]
    for name in ops.OPS:
        assert getattr(torch.ops.torchgpe, name.split("::")[1]).default is not None


@needs_kernels
def test_gd_pairs_op_contract():
    for args in _samples():
        torch.library.opcheck(torch.ops.torchgpe.gd_pairs.default, args)


@needs_kernels
def test_gd_pairs_vjp_op_contract():
    gen = make_generator(4)
    for args in _samples()[::2]:
        outs = torch.ops.torchgpe.gd_pairs(*args)
        cots = [torch.randn(t.shape, generator=gen, dtype=F64) for t in outs[:2]]
        for needs in ([True, True, True, True, False, True], [False, True] + [False] * 4):
            vjp_args = args[:10] + args[12:14] + (*outs, *cots, needs)
            torch.library.opcheck(torch.ops.torchgpe.gd_pairs_vjp.default, vjp_args)


@needs_kernels
def test_gd_solve_and_posed_ops_contract():
    """The general path's flat solve (with and without its terms) and the posed batches
    (with and without tangents)."""
    from torchgpe.contact.growth_distance import _prepare

    box, hexa, hole = _bodies()
    gen = make_generator(8)
    pi, pj = random_pose((3,), gen, scale=0.1), random_pose((), gen, scale=0.1)
    pairs = _prepare(box, pi, hexa, pj, 50, 1e-10, None)
    inputs = tuple(t.detach() for t in pairs.inputs)
    for terms in (False, True):
        torch.library.opcheck(torch.ops.torchgpe.gd_solve.default,
                              inputs + (None, _params(F64, 50, 1e-10), terms))
    V_i, p_i, c_i = (t.detach() for t in hole.stacked())
    V_j, p_j, c_j = (t.detach() for t in (hexa.centered_vertices.unsqueeze(0),
                                          hexa.p.reshape(1), hexa.center.unsqueeze(0)))
    dX = torch.randn(3, 2, 7, generator=gen, dtype=F64)
    for tangents in (None, dX):
        torch.library.opcheck(torch.ops.torchgpe.gd_posed.default,
                              (pi, tangents, V_i, p_i, c_i, pj, V_j, p_j, c_j, 1e-18, None,
                               _params(F64, 50, 1e-10)))


def _socp(B=3, m=2, seed=5):
    gen = make_generator(seed)
    A = torch.randn(B, 3 * m, 3 * m, generator=gen, dtype=F64)
    Q = A @ A.transpose(-1, -2) + torch.eye(3 * m, dtype=F64)
    c = torch.randn(B, 3 * m, generator=gen, dtype=F64)
    c[:, 0::3] = c[:, 0::3].abs() + 1.0
    tau = torch.full((B,), 1e-3, dtype=F64)
    return Q, c, tau


@needs_kernels
def test_socp_ops_contract():
    Q, c, tau = _socp()
    torch.library.opcheck(torch.ops.torchgpe.socp_solve.default,
                          (Q, c, tau, 0.0, None, 50, 8, _TOLERANCES))
    g, z, tau_used, _, status = torch.ops.torchgpe.socp_solve(Q, c, tau, 0.0, None, 50, 8,
                                                              _TOLERANCES)
    assert bool((status == tg.SolverStatus.CONVERGED).all())
    torch.library.opcheck(torch.ops.torchgpe.socp_solve.default,
                          (Q, c, tau, 0.0, g, 50, 8, _TOLERANCES))
    torch.library.opcheck(torch.ops.torchgpe.socp_sensitivity.default,
                          (Q, g, z, tau_used, c))


@needs_kernels
def test_model_ops_contract():
    """The compiled model (values and Jacobian) and the compiled estimate, on the rect
    peg's model with its own readings."""
    from estimation._problems import XI_TRUE, reference_problem
    from torchgpe.estimation.model import compiled_model, compiled_steps
    from torchgpe.geometry.pose import pose_compose
    from torchgpe.ops.model import LMOptions

    spec, model, fp, gamma = reference_problem()
    T = fp.shape[0]
    a = compiled_model(model)
    steps = compiled_steps(model, fp, gamma, T)
    pose, dpose = model.parameterization.linearize(XI_TRUE[0])
    X = pose_compose(fp, pose.expand(T, 7))
    dX = torch.randn(T, 3, 7, generator=make_generator(9), dtype=F64)
    for tangents in (dX, dX[:, :0]):
        torch.library.opcheck(torch.ops.torchgpe.model_linearize.default,
                              (*a, *steps, X, tangents, None, None, 1, T))
    nominal, basis = model.parameterization.pose_basis()
    options = LMOptions(nominal, basis, 20, 1e-10, 1e-12, 1e-3,
                        torch.ones(1, dtype=F64), None, None, None, True, None, None, None)
    xi = XI_TRUE[0].expand(2, 3) + 1e-4
    for jacobian in (False, True):
        torch.library.opcheck(torch.ops.torchgpe.lm_solve.default,
                              (*a, *steps, *options, fp.unsqueeze(0), xi, 1, 2, T, jacobian))


def test_the_socp_ops_run_their_pytorch_twins_without_kernels(monkeypatch):
    """Off the CPU, or on a CPU without the compiled kernels, the force ops run their
    PyTorch twins (registered by forces/_native.py): the same outputs as the twin itself,
    and (with the kernels) as the C kernel to the solvers' tolerance."""
    from torchgpe.forces._native import sensitivity_solve
    from torchgpe.forces._pdip import pdip_solve
    from torchgpe.ops._library import twin

    Q, c, tau = _socp()
    args = (Q, c, tau, 0.0, None, 50, 8, _TOLERANCES)
    assert twin("torchgpe::socp_solve") is not None
    with_kernels = torch.ops.torchgpe.socp_solve(*args) if _kernels.available() else None
    monkeypatch.setattr(_kernels, "available", lambda: False)
    before = _kernels.calls["socp_solve"]
    g, z, tau_used, iters, status = torch.ops.torchgpe.socp_solve(*args)
    assert _kernels.calls["socp_solve"] == before  # not the kernel
    reference = pdip_solve(Q, c, tau, 0.0, None, max_iter=50, warm_budget=8)
    for a, b in zip((g, z, tau_used, iters, status), reference):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    u = torch.ops.torchgpe.socp_sensitivity(Q, g, z, tau_used, c)
    torch.testing.assert_close(u, sensitivity_solve(Q, g, z, tau_used, c)[0], rtol=0, atol=0)
    if with_kernels is not None:
        torch.testing.assert_close(g, with_kernels[0], rtol=1e-8, atol=1e-10)


def _one_graph(fn, *args):
    """``fn`` compiled with fullgraph=True (which raises at a graph break): its values and
    input gradients against eager's, and the graph breaks ``torch._dynamo.explain``
    counts."""
    torch._dynamo.reset()
    compiled = torch.compile(fn, fullgraph=True, backend="inductor")
    results = []
    for f in (compiled, fn):
        leaves = [a.detach().clone().requires_grad_() for a in args]
        value = f(*leaves)
        value.backward()
        results.append((value.detach(), [a.grad for a in leaves]))
    (v_c, g_c), (v_e, g_e) = results
    torch.testing.assert_close(v_c, v_e, rtol=1e-12, atol=1e-14)
    for a, b in zip(g_c, g_e):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)
    return torch._dynamo.explain(fn)(*args).graph_break_count


@needs_kernels
def test_growth_distance_compiles_in_one_graph():
    box, hexa, hole = _bodies()
    gen = make_generator(6)
    pi, pj = random_pose((5,), gen, scale=0.1), random_pose((), gen, scale=0.1)

    def total(a, b):
        r = tg.growth_distance(box, a, hole, b)
        return r.sigma.sum() + r.point.square().sum() + r.normal[..., 0].sum()

    assert _one_graph(total, pi, pj) == 0
    assert _one_graph(lambda a, b: tg.growth_distance(box, a, hexa, b).sigma.sum(), pi, pj) == 0


@needs_kernels
def test_force_layer_compiles_in_one_graph():
    gen = make_generator(7)
    m, n, B = 3, 6, 4
    P = torch.randn(B, n, 3 * m, generator=gen, dtype=F64)
    gamma = torch.randn(B, n, generator=gen, dtype=F64)
    w = torch.rand(B, m, generator=gen, dtype=F64) + 0.1
    layer = tg.ContactForceLayer(m, n, 0.5)
    assert _one_graph(lambda P, g: layer(P, g, w).square().sum(), P, gamma) == 0


@needs_kernels
def test_contact_model_compiles_in_one_graph():
    """ContactModel.forward (its growth distances, sensor maps and force layer) in one
    graph: the cost, and its gradients to xi and to the readings."""
    from estimation._problems import XI_TRUE, reference_problem

    _, model, fp, gamma = reference_problem()
    xi = XI_TRUE[0] + torch.tensor([4e-4, -3e-4, 0.01], dtype=F64)

    def cost(x, g):
        return model(x, fp, g).residual.square().sum()

    assert _one_graph(cost, xi, gamma) == 0
