"""The compiled growth-distance kernel against its pure-PyTorch reference path, and the
one loader (torchgpe._kernels) that both compiled solvers go through."""

import contextlib
import os
import shutil

import pytest
import torch

import torchgpe as tg
from torchgpe import SolverStatus, _kernels
from _helpers import (general_kernel_path, make_generator, random_body, random_pose,
                      reference_path)

F64, F32 = torch.float64, torch.float32
FIELDS = ("sigma", "normal", "point", "witness_i", "witness_j")
needs_kernel = pytest.mark.skipif(
    os.environ.get("TORCHGPE_NO_CKERNEL", "") not in ("", "0"), reason="kernels disabled")


def _bodies(gen, dtype=F64):
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0, learnable=True).to(dtype)
    body = random_body(gen, n=9, p=7.5, elongation=(2.0, 1.0, 0.6), learnable=True).to(dtype)
    return box, body


def _run(geom_i, pose_i, geom_j, pose_j, weights, tangent, **kw):
    """Values, gradients (poses, vertices, p) of a weighted sum of every field, and the
    jvp of every field along a pose tangent."""
    pi = pose_i.detach().clone().requires_grad_()
    pj = pose_j.detach().clone().requires_grad_()
    params = [geom_i.vertices, geom_i.p, geom_j.vertices, geom_j.p]
    r = tg.growth_distance(geom_i, pi, geom_j, pj, **kw)
    loss = sum((getattr(r, f) * w).sum() for f, w in zip(FIELDS, weights))
    grads = torch.autograd.grad(loss, [pi, pj] + params)
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(pose_j.detach(), tangent)
        rd = tg.growth_distance(geom_i, pose_i.detach(), geom_j, dual, **kw)
        jvps = [torch.autograd.forward_ad.unpack_dual(getattr(rd, f)).tangent for f in FIELDS]
    values = [getattr(r, f).detach() for f in FIELDS]
    return r, values, grads, jvps


@needs_kernel
def test_kernel_matches_the_pytorch_path_to_1e_10():
    """Values, every gradient and the jvps agree in float64, over separated, touching and
    penetrating pairs, a non-integral p, warm and cold starts, and a compound."""
    gen = make_generator(70)
    box, body = _bodies(gen)
    B = 64
    pose_i = random_pose((B,), gen, scale=0.02)
    pose_j = random_pose((B,), gen, scale=1.5)
    weights = [torch.randn(B, *((3,) if f != "sigma" else ()), generator=gen, dtype=F64)
               for f in FIELDS]
    tangent = torch.randn(B, 7, generator=gen, dtype=F64)
    warm = torch.randn(B, 3, generator=gen, dtype=F64)
    for kw in ({}, {"initial_normal": warm}):
        r_k, *out_k = _run(box, pose_i, body, pose_j, weights, tangent, **kw)
        with reference_path():
            r_p, *out_p = _run(box, pose_i, body, pose_j, weights, tangent, **kw)
        assert r_k.converged.all() and r_p.converged.all()
        assert (r_k.sigma < 1).any() and (r_k.sigma > 1).any()
        for a_list, b_list in zip(out_k, out_p):
            for a, b in zip(a_list, b_list):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
        assert (r_k.iterations - r_p.iterations).abs().max() <= 1


@needs_kernel
def test_kernel_matches_the_pytorch_path_on_compounds_and_high_p():
    """The continuation in p (hole pieces at p = 150) and per-piece vertex sets."""
    from torchgpe.datasets import peg_in_hole as pih

    spec = pih.rect_peg()
    model = pih.nominal_model(spec)
    gen = make_generator(71)
    pose = random_pose((16,), gen, scale=0.002, offset=(0.0, 0.0, 0.03))
    env = model.environment_pose
    kw = dict(geom_i=model.object_geometry, geom_j=model.environment_geometry)
    r_k = tg.growth_distance(kw["geom_i"], pose, kw["geom_j"], env)
    with reference_path():
        r_p = tg.growth_distance(kw["geom_i"], pose, kw["geom_j"], env)
    assert torch.equal(r_k.converged, r_p.converged) and r_k.converged.all()
    for f in FIELDS:
        torch.testing.assert_close(getattr(r_k, f), getattr(r_p, f), rtol=0, atol=1e-10)


@needs_kernel
def test_float32_kernel_agrees_with_float64():
    gen = make_generator(72)
    box, body = _bodies(gen)
    pose_i, pose_j = random_pose((200,), gen, scale=0.02), random_pose((200,), gen, scale=1.5)
    with torch.no_grad():
        r64 = tg.growth_distance(box, pose_i, body, pose_j)
        r32 = tg.growth_distance(box.to(F32), pose_i.float(), body.to(F32), pose_j.float())
    assert r32.sigma.dtype == F32 and r32.converged.all() and r64.converged.all()
    torch.testing.assert_close(r32.sigma.double(), r64.sigma, rtol=2e-4, atol=0)
    torch.testing.assert_close(r32.normal.double(), r64.normal, rtol=0, atol=2e-3)


@needs_kernel
def test_threads_give_bitwise_identical_results():
    gen = make_generator(73)
    box, body = _bodies(gen)
    pose_i, pose_j = random_pose((3000,), gen, scale=0.02), random_pose((3000,), gen, scale=1.5)
    _assert_thread_independent(box, pose_i, body, pose_j)


def _assert_thread_independent(geom_i, pose_i, geom_j, pose_j):
    """Bitwise the same results on 1, 2 and 4 threads; returns the 1-thread result."""
    threads = torch.get_num_threads()
    out = []
    try:
        for n in (1, 2, 4):
            torch.set_num_threads(n)
            with torch.no_grad():
                out.append(tg.growth_distance(geom_i, pose_i, geom_j, pose_j))
    finally:
        torch.set_num_threads(threads)
    for r in out[1:]:
        for f in FIELDS + ("iterations", "status"):
            assert torch.equal(getattr(r, f), getattr(out[0], f))
    return out[0]


@needs_kernel
def test_growth_distance_really_runs_on_the_kernel():
    """Fails if dispatch silently routes CPU calls to the PyTorch path."""
    assert _kernels.available(), _kernels.unavailable_reason()
    gen = make_generator(74)
    box, body = _bodies(gen)
    before = _kernels.calls.copy()
    with torch.no_grad():
        tg.growth_distance(box, random_pose((3,), gen), body, random_pose((3,), gen))
    r = tg.growth_distance(box, random_pose((3,), gen), body, random_pose((3,), gen))
    r.sigma.sum().backward()
    assert _kernels.calls["growth_distance_pairs"] == before["growth_distance_pairs"] + 2
    assert _kernels.calls["growth_distance_pairs_vjp"] == \
        before["growth_distance_pairs_vjp"] + 1
    # forward mode and the general path: the batch solve kernel
    with torch.autograd.forward_ad.dual_level():
        pose = torch.autograd.forward_ad.make_dual(random_pose((3,), gen),
                                                   torch.randn(3, 7, generator=gen, dtype=F64))
        tg.growth_distance(box, pose, body, random_pose((3,), gen))
    with general_kernel_path():
        tg.growth_distance(box, random_pose((3,), gen), body, random_pose((3,), gen))
    assert _kernels.calls["growth_distance"] == before["growth_distance"] + 2
    assert _kernels.calls["growth_distance_pairs"] == before["growth_distance_pairs"] + 2


def test_status_is_reported_and_converged_derives_from_it():
    gen = make_generator(75)
    box, body = _bodies(gen)
    pose_j = random_pose((20,), gen, scale=1.5)
    r = tg.growth_distance(box, tg.identity_pose(), body, pose_j, max_iterations=1)
    assert r.status.dtype == torch.int64
    assert set(r.status.tolist()) <= {int(s) for s in SolverStatus}
    assert (r.status == SolverStatus.MAX_ITERATIONS).any()
    assert torch.equal(r.converged, r.status == SolverStatus.CONVERGED)
    same = tg.growth_distance(box, tg.identity_pose(), box, tg.identity_pose())
    assert int(same.status) == SolverStatus.DEGENERATE


def test_non_converged_elements_carry_no_gradient():
    gen = make_generator(76)
    box, body = _bodies(gen)
    pose_j = random_pose((20,), gen, scale=1.5).requires_grad_()
    r = tg.growth_distance(box, tg.identity_pose(), body, pose_j, max_iterations=2)
    bad = ~r.converged
    assert bad.any() and r.converged.any()
    for f in FIELDS:
        (g,) = torch.autograd.grad(getattr(r, f).sum(), pose_j, retain_graph=True)
        assert (g[bad] == 0).all() and (g[~bad] != 0).any()
    same = tg.growth_distance(box, tg.identity_pose(), box,
                              tg.identity_pose().requires_grad_())
    (gv,) = torch.autograd.grad(same.normal.sum(), box.vertices)
    assert (gv == 0).all()


def _copy_library(tmp_path):
    src = _kernels._library_path()
    dst = tmp_path / src.name
    shutil.copy(src, dst)
    return dst


@needs_kernel
def test_loader_refuses_world_writable_and_stale_libraries(tmp_path, monkeypatch):
    lib = _copy_library(tmp_path)
    monkeypatch.setattr(_kernels, "_library_path", lambda: lib)
    os.chmod(tmp_path, 0o755)
    os.chmod(lib, 0o757)
    assert "writable by other users" in _kernels._load()[1]
    os.chmod(lib, 0o755)
    os.chmod(tmp_path, 0o777)
    assert "writable by other users" in _kernels._load()[1]
    os.chmod(tmp_path, 0o755)
    assert _kernels._load()[0] is not None  # the same file, safely placed, loads
    monkeypatch.setattr(_kernels, "source_digest", lambda: "0" * 16)
    assert "built from other sources" in _kernels._load()[1]
    truncated = tmp_path / "truncated" / lib.name  # (never overwrite a mapped library)
    truncated.parent.mkdir(mode=0o755)
    truncated.write_bytes(lib.read_bytes()[:100])
    os.chmod(truncated, 0o755)
    monkeypatch.setattr(_kernels, "_library_path", lambda: truncated)
    assert "could not be loaded" in _kernels._load()[1]  # an error, not a crash


def test_disabled_kernels_keep_every_solver_working(monkeypatch):
    monkeypatch.setenv("TORCHGPE_NO_CKERNEL", "1")
    assert _kernels._load() == (None, "disabled by TORCHGPE_NO_CKERNEL")


@needs_kernel
def test_results_do_not_depend_on_batch_composition():
    """The same pairs alone, in a batch of 64 and inside a batch of 4096 (where the PyTorch
    path would switch to its float32 presolve): bitwise the same on the kernel."""
    gen = make_generator(77)
    needle = tg.SupportGeometry.box([0.05, 5e-4, 5e-4], p=10.0)
    box, _ = _bodies(gen)
    pose_i = random_pose((4096,), gen, scale=0.02)
    pose_j = random_pose((4096,), gen, scale=0.06)
    with torch.no_grad():
        big = tg.growth_distance(needle, pose_i, box, pose_j)
        small = tg.growth_distance(needle, pose_i[:64], box, pose_j[:64])
        one = tg.growth_distance(needle, pose_i[5:6], box, pose_j[5:6])
    for f in FIELDS + ("status", "iterations", "residual"):
        assert torch.equal(getattr(small, f), getattr(big, f)[:64])
        assert torch.equal(getattr(one, f), getattr(big, f)[5:6])


def _piece(gen, n, p, size, offset):
    pts = torch.randn(n, 3, generator=gen, dtype=F64)
    pts = pts / pts.norm(dim=-1, keepdim=True) * torch.tensor(size, dtype=F64)
    return tg.SupportGeometry.from_points(pts - pts.mean(0) + torch.tensor(offset, dtype=F64),
                                          p, center="centroid")


def _posed_case(gen, dtype=F64):
    """A compound object (2 pieces) against a compound environment (3 pieces) at one
    environment pose; the last object pose puts a piece centre on an environment piece's
    (a DEGENERATE pair)."""
    obj = tg.SupportCompound([_piece(gen, 8, 12.0, (0.03, 0.02, 0.015), (0.0, 0.0, 0.02)),
                              _piece(gen, 8, 20.0, (0.02, 0.03, 0.02), (0.0, 0.0, -0.03))])
    env = tg.SupportCompound([_piece(gen, 10, 9.5, (0.05, 0.03, 0.03), (0.1 * c - 0.1, 0, 0))
                              for c in range(3)])
    obj, env = obj.to(dtype), env.to(dtype)
    pose_j = random_pose((), gen, scale=0.05, dtype=dtype)
    pose_i = random_pose((4, 5), gen, scale=0.1, dtype=dtype)
    with torch.no_grad():  # object piece 0's centre onto environment piece 1's
        _, _, c_i = obj.stacked()
        _, _, c_j = env.stacked()
        target = tg.pose_apply(pose_j, c_j[1])
        R = tg.quaternion_to_matrix(pose_i[-1, -1, 3:])
        pose_i[-1, -1, :3] = target - R @ c_i[0]
    return obj, env, pose_i, pose_j


@needs_kernel
@pytest.mark.parametrize("kw", [{}, {"max_iterations": 2}, {"initial_normal": "warm"}])
def test_posed_kernel_matches_the_general_paths(kw):
    """Object poses against one environment pose run in one fused kernel call (poses to
    features, for inference and for the lean Jacobian's tangents); it agrees with the
    general kernel path (environment pose per pair) and with the PyTorch path."""
    gen = make_generator(78)
    obj, env, pose_i, pose_j = _posed_case(gen)
    if "initial_normal" in kw:
        kw = {"initial_normal": torch.randn(4, 5, 2, 3, 3, generator=gen, dtype=F64)}
    before = _kernels.calls["growth_distance_pairs"]
    with torch.no_grad():
        fused = tg.growth_distance(obj, pose_i, env, pose_j, **kw)
        per_pair = tg.growth_distance(obj, pose_i, env, pose_j.expand(4, 5, 7), **kw)
        with general_kernel_path():
            general = tg.growth_distance(obj, pose_i, env, pose_j, **kw)
        with reference_path():
            ref = tg.growth_distance(obj, pose_i, env, pose_j, **kw)
    assert _kernels.calls["growth_distance_pairs"] == before + 2
    assert fused.sigma.shape == (4, 5, 2, 3)
    assert int(fused.status[-1, -1, 0, 1]) == int(SolverStatus.DEGENERATE)
    if "max_iterations" not in kw:
        assert int(fused.converged.sum()) == fused.sigma.numel() - 1
    else:
        assert bool((fused.status == SolverStatus.MAX_ITERATIONS).any())
    for other in (per_pair, general, ref):
        assert torch.equal(fused.status, other.status)
        for f in FIELDS:
            torch.testing.assert_close(getattr(fused, f), getattr(other, f), rtol=1e-10,
                                       atol=1e-12)
    # tangents: the fused kernel against the eager rule on the general path
    from torchgpe.contact.growth_distance import growth_distance_tangent
    dX = torch.randn(4, 5, 3, 7, generator=gen, dtype=F64)
    before = _kernels.calls["growth_distance_posed"]
    res, *tan = growth_distance_tangent(obj, pose_i, dX, env, pose_j, **kw)
    assert _kernels.calls["growth_distance_posed"] == before + 1
    with reference_path():
        res_r, *tan_r = growth_distance_tangent(obj, pose_i, dX, env, pose_j, **kw)
    assert torch.equal(res.status, res_r.status)
    for a, b in zip(tan, tan_r):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10 * float(b.abs().max()))
        assert bool((a[~res.converged] == 0).all())


@needs_kernel
def test_posed_kernel_threads_and_float32():
    gen = make_generator(79)
    obj, env, pose_i, pose_j = _posed_case(gen)
    pose_i = random_pose((300,), gen, scale=0.08)  # 1800 pairs: several threads
    r64 = _assert_thread_independent(obj, pose_i, env, pose_j)
    with torch.no_grad():
        r32 = tg.growth_distance(obj.to(F32), pose_i.float(), env.to(F32), pose_j.float())
    both = r32.converged & r64.converged
    assert r32.sigma.dtype == F32 and float(both.float().mean()) > 0.95
    torch.testing.assert_close(r32.sigma[both].double(), r64.sigma[both], rtol=1e-4,
                               atol=1e-5)


# ---- the one-call pairs kernel: growth_distance with a compiled backward on the CPU


def _learnable_posed_case(gen):
    obj, env, pose_i, pose_j = _posed_case(gen)
    for piece in list(obj.pieces) + list(env.pieces):
        piece.vertices = torch.nn.Parameter(piece.vertices.detach().clone())
        piece.p = torch.nn.Parameter(piece.p.detach().clone())
    return obj, env, pose_i, pose_j


def _pairs_case(name, gen):
    """(geom_i, pose_i, geom_j, pose_j, kwargs) for each way a call can be shaped."""
    box, body = _bodies(gen)
    if name == "per-pair":
        return box, random_pose((6,), gen, scale=0.02), body, random_pose((6,), gen, scale=1.5), {}
    if name == "shared-pose_i":
        return box, random_pose((), gen, scale=0.02), body, random_pose((2, 3), gen, scale=1.5), {}
    if name == "broadcast":
        return box, random_pose((5, 1), gen, scale=0.02), body, random_pose((1, 4), gen,
                                                                            scale=1.5), {}
    obj, env, pose_i, pose_j = _learnable_posed_case(gen)
    if name == "compounds-warm":
        warm = torch.randn(4, 5, 2, 3, 3, generator=gen, dtype=F64)
        return obj, pose_i, env, pose_j, {"initial_normal": warm}
    if name == "compounds-capped":  # MAX_ITERATIONS elements and a DEGENERATE pair
        return obj, pose_i, env, pose_j, {"max_iterations": 3}
    if name == "compound-j-shared-pose_i":
        return box, random_pose((), gen, scale=0.02), env, random_pose((7,), gen, scale=0.3), {}
    raise KeyError(name)


def _values_and_grads(geom_i, pose_i, geom_j, pose_j, kw, gen, create_graph=False,
                      fields=FIELDS):
    pi = pose_i.detach().clone().requires_grad_()
    pj = pose_j.detach().clone().requires_grad_()
    params = [t for t in list(geom_i.parameters()) + list(geom_j.parameters())]
    r = tg.growth_distance(geom_i, pi, geom_j, pj, **kw)
    weights = [torch.randn(getattr(r, f).shape, generator=gen, dtype=F64) for f in fields]
    loss = sum((getattr(r, f) * w).sum() for f, w in zip(fields, weights))
    grads = torch.autograd.grad(loss, [pi, pj] + params, create_graph=create_graph)
    return r, grads, (pi, pj, params)


@needs_kernel
@pytest.mark.parametrize("fields", [FIELDS, ("sigma",)], ids=["every-output", "sigma-alone"])
@pytest.mark.parametrize("name", ["per-pair", "shared-pose_i", "broadcast", "compounds-warm",
                                  "compounds-capped", "compound-j-shared-pose_i"])
def test_pairs_kernel_matches_the_general_path(name, fields):
    """Values, statuses and every gradient (both poses, every piece's vertices and p) of the
    one-call kernel and its compiled backward, against the general path (tensor-op set-up,
    GrowthDistance's autograd rules), to 1e-10 in float64; elements that did not converge
    carry exactly zero gradient. A loss of sigma alone takes the backward that uses the
    forward's arms and no support Hessian."""
    geom_i, pose_i, geom_j, pose_j, kw = _pairs_case(name, make_generator(80))
    before = _kernels.calls.copy()
    r_k, g_k, _ = _values_and_grads(geom_i, pose_i, geom_j, pose_j, kw, make_generator(1),
                                    fields=fields)
    assert _kernels.calls["growth_distance_pairs"] == before["growth_distance_pairs"] + 1
    assert _kernels.calls["growth_distance_pairs_vjp"] == \
        before["growth_distance_pairs_vjp"] + 1
    with general_kernel_path():
        r_g, g_g, _ = _values_and_grads(geom_i, pose_i, geom_j, pose_j, kw, make_generator(1),
                                        fields=fields)
    assert _kernels.calls["growth_distance_pairs"] == before["growth_distance_pairs"] + 1
    assert torch.equal(r_k.status, r_g.status)  # (rotations rounded apart: +-1 iteration)
    assert (r_k.iterations - r_g.iterations).abs().max() <= 1
    for f in FIELDS:
        torch.testing.assert_close(getattr(r_k, f), getattr(r_g, f), rtol=1e-10, atol=1e-10)
    for a, b in zip(g_k, g_g):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10 * max(1.0, float(b.abs().max())))
    if name == "compounds-capped":
        assert not r_k.converged.all() and r_k.converged.any()
        assert (r_k.status == SolverStatus.DEGENERATE).sum() == 1
        # an object pose whose every pair failed gets exactly zero gradient
        dead = ~r_k.converged.reshape(20, -1).any(-1)
        if bool(dead.any()):
            assert bool((g_k[0].reshape(20, 7)[dead] == 0).all())


@needs_kernel
def test_pairs_kernel_gradcheck_and_double_backward():
    """gradcheck of the compiled backward in float64 (poses, vertices, p), and a backward
    taken with create_graph=True (it differentiates the general path) gives the general
    path's second derivatives."""
    gen = make_generator(81)
    a = random_body(gen, n=8, p=6.0)  # buffers: replaced by the inputs below
    b = random_body(gen, n=9, p=7.0)
    pi, pj = random_pose((2,), gen, scale=0.1), random_pose((2,), gen, offset=(1.4, 0, 0))

    def f(pi, pj, Va, pa):
        a.vertices, a.p = Va, pa
        r = tg.growth_distance(a, pi, b, pj)
        return r.sigma, r.point, r.normal, r.witness_j

    def sigma_alone(pi, pj, Va, pa):  # the backward that takes the forward's arms
        a.vertices, a.p = Va, pa
        return tg.growth_distance(a, pi, b, pj).sigma

    Va, pa = a.vertices.detach().clone(), a.p.detach().clone()
    inputs = [t.clone().requires_grad_() for t in (pi, pj, Va, pa)]
    before = _kernels.calls["growth_distance_pairs_vjp"]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
    assert torch.autograd.gradcheck(sigma_alone, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
    assert torch.autograd.gradcheck(lambda pi, pj: sigma_alone(pi, pj, Va, pa), inputs[:2],
                                    eps=1e-6, atol=1e-6, rtol=1e-5)  # no vertex terms
    assert _kernels.calls["growth_distance_pairs_vjp"] > before

    def hessian_row():
        x = pj.clone().requires_grad_()
        r = tg.growth_distance(a, pi, b, x)
        (g,) = torch.autograd.grad(r.sigma.sum(), [x], create_graph=True)
        (h,) = torch.autograd.grad(g[:, 0].sum(), [x])
        return g.detach(), h

    g_k, h_k = hessian_row()
    with general_kernel_path():
        g_g, h_g = hessian_row()
    torch.testing.assert_close(g_k, g_g, rtol=0, atol=1e-12)
    torch.testing.assert_close(h_k, h_g, rtol=1e-9, atol=1e-9)


@needs_kernel
def test_pairs_kernel_outputs_can_be_modified_in_place():
    """As any tensor a user gets: in place on a differentiable output, then backward."""
    gen = make_generator(84)
    box, body = _bodies(gen)
    pj = random_pose((3,), gen, scale=1.5).requires_grad_()
    r = tg.growth_distance(box, random_pose((3,), gen, scale=0.02), body, pj)
    r.sigma.mul_(2.0)
    r.point.add_(1.0)
    (r.sigma.sum() + r.point.sum()).backward()
    assert pj.grad is not None and bool(torch.isfinite(pj.grad).all())
    with torch.no_grad():
        q = tg.growth_distance(box, random_pose((3,), gen, scale=0.02), body, pj)
    before = q.residual.clone()
    q.sigma.mul_(2.0)  # (views of shared buffers under no_grad: the others stay)
    assert torch.equal(q.residual, before)


@needs_kernel
def test_pairs_kernel_result_is_an_ordinary_result_whenever_its_fields_are_read():
    """The fields of a kernel result are views made when first read: read late, under
    no_grad, replaced, copied or pickled, they are what a result built at once holds."""
    import copy
    import dataclasses
    import pickle

    gen = make_generator(85)
    box, body = _bodies(gen)
    pj = random_pose((3,), gen, scale=1.5).requires_grad_()
    pi = random_pose((3,), gen, scale=0.02)
    r = tg.growth_distance(box, pi, body, pj)
    with general_kernel_path():
        ref = tg.growth_distance(box, pi, body, pj)
    with torch.no_grad():
        late = r.normal  # read first under no_grad: still differentiable
    assert late.requires_grad
    (g,) = torch.autograd.grad(late.sum(), [pj])
    (g_ref,) = torch.autograd.grad(ref.normal.sum(), [pj])
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-12)
    for other in (dataclasses.replace(r, sigma=r.sigma * 2), copy.copy(r),
                  pickle.loads(pickle.dumps(tg.growth_distance(box, pi, body, pj.detach())))):
        assert type(other) is tg.GrowthDistanceResult
        torch.testing.assert_close(other.point, ref.point.detach(), rtol=1e-12, atol=1e-12)
        assert torch.equal(other.status, ref.status)
    assert "sigma=" in repr(r) and r.converged.all()
    with pytest.raises(AttributeError, match="no attribute 'sigmaa'"):
        r.sigmaa


@needs_kernel
def test_pairs_kernel_gradients_are_deterministic_and_thread_independent():
    """Shared gradients (vertices, p, a shared pose) are summed per range and then in range
    order: repeated runs are bitwise equal, and 1, 2 and 4 threads agree to rounding."""
    gen = make_generator(82)
    box, body = _bodies(gen)
    pose_i, pose_j = random_pose((), gen, scale=0.02), random_pose((3000,), gen, scale=1.5)
    threads = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2, 4, 4):
            torch.set_num_threads(n)
            _, grads, _ = _values_and_grads(box, pose_i, body, pose_j, {}, make_generator(2))
            if n in out:
                assert all(torch.equal(a, b) for a, b in zip(grads, out[n]))
            out[n] = grads
    finally:
        torch.set_num_threads(threads)
    for n in (2, 4):
        for a, b in zip(out[n], out[1]):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))


@needs_kernel
def test_pairs_kernel_float32_gradients_follow_float64():
    gen = make_generator(83)
    box, body = _bodies(gen)
    pose_i, pose_j = random_pose((64,), gen, scale=0.02), random_pose((64,), gen, scale=1.5)
    _, g64, _ = _values_and_grads(box, pose_i, body, pose_j, {}, make_generator(3))
    box32, body32 = box.to(F32), body.to(F32)
    pi = pose_i.float().requires_grad_()
    pj = pose_j.float().requires_grad_()
    r = tg.growth_distance(box32, pi, body32, pj)
    gen3 = make_generator(3)  # the float64 run's weights: the same seed, the same order
    ws = [torch.randn(getattr(r, f).shape, generator=gen3, dtype=F64).float() for f in FIELDS]
    loss = sum((getattr(r, f) * w).sum() for f, w in zip(FIELDS, ws))
    g32 = torch.autograd.grad(loss, [pi, pj, box32.vertices, box32.p, body32.vertices,
                                     body32.p])
    assert r.converged.all()
    for a, b in zip(g32, g64):
        torch.testing.assert_close(a.double(), b, rtol=0, atol=2e-3 * float(b.abs().max()))


# ---- lock-step lanes: several pairs per vector, each bit for bit its one-pair solve


@contextlib.contextmanager
def _lanes(mode):
    from torchgpe.contact import _solver
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_solver, "KERNEL_LANES", mode)
        yield


def _lane_case(name, gen):
    """(geom_i, pose_i, geom_j, pose_j, kwargs): integral exponents (what lanes take), one
    per body or one per piece ("compounds-mixed-p", as a user's mesh pieces have), odd batch
    sizes (a partial last group), and pairs whose iteration counts differ."""
    if name in ("pairs", "float32"):
        box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
        body = random_body(gen, n=9, p=16.0, elongation=(2.0, 1.0, 0.6))
        pi, pj = random_pose((997,), gen, scale=0.05), random_pose((997,), gen, scale=0.12)
        if name == "float32":
            return box.to(F32), pi.float(), body.to(F32), pj.float(), {}
        return box, pi, body, pj, {}
    if name == "needle-high-p":  # slivers and p = 400: continuation in p for some pairs
        needle = tg.SupportGeometry.box([0.05, 5e-4, 5e-4], p=400.0)
        box = tg.SupportGeometry.box([0.04, 0.03, 0.01], p=400.0)
        return (needle, random_pose((513,), gen, scale=0.02), box,
                random_pose((513,), gen, scale=0.05), {})
    mixed = name == "compounds-mixed-p"
    obj = tg.SupportCompound([_piece(gen, 8, 12.0, (0.03, 0.02, 0.015), (0.0, 0.0, 0.02)),
                              _piece(gen, 8, 31.0 if mixed else 12.0, (0.02, 0.03, 0.02),
                                     (0.0, 0.0, -0.03))])
    env = tg.SupportCompound([_piece(gen, 10, (16.0, 180.0, 7.0)[c] if mixed else 16.0,
                                     (0.05, 0.03, 0.03), (0.1 * c - 0.1, 0, 0))
                              for c in range(3)])
    pose_j = random_pose((), gen, scale=0.05)
    pose_i = random_pose((7, 5), gen, scale=0.1)
    with torch.no_grad():  # a DEGENERATE pair: object piece 0's centre on env piece 1's
        _, _, c_i = obj.stacked()
        _, _, c_j = env.stacked()
        R = tg.quaternion_to_matrix(pose_i[-1, -1, 3:])
        pose_i[-1, -1, :3] = tg.pose_apply(pose_j, c_j[1]) - R @ c_i[0]
    kw = {"compounds": {}, "compounds-mixed-p": {}, "compounds-capped": {"max_iterations": 2},
          "compounds-warm": {"initial_normal": torch.randn(7, 5, 2, 3, 3, generator=gen,
                                                          dtype=F64)}}[name]
    return obj, pose_i, env, pose_j, kw


@needs_kernel
def test_lane_widths_follow_the_mode():
    from torchgpe.contact import _solver
    from torchgpe.ops.growth_distance import lane_width

    widths = {}
    for mode in (0, 1, 2):
        with _lanes(mode):
            widths[mode] = (lane_width(F64, _solver.KERNEL_LANES),
                            lane_width(F32, _solver.KERNEL_LANES))
    assert widths[0] == (0, 0) and widths[1] == (2, 4)
    assert widths[2] in ((2, 4), (4, 8))  # (4, 8) where the CPU has AVX2


@needs_kernel
@pytest.mark.parametrize("name", ["pairs", "float32", "needle-high-p", "compounds",
                                  "compounds-mixed-p", "compounds-capped", "compounds-warm"])
def test_lanes_give_the_one_pair_results_bit_for_bit(name):
    """Every output, status, iteration count and residual, the posed kernel's tangents and
    the flat solve's outputs, with the pairs solved in 16-byte lanes, in the widest lanes
    and one at a time: equal bit for bit (a pair's result does not depend on the lanes
    beside it)."""
    from torchgpe.contact.growth_distance import growth_distance_tangent
    geom_i, pose_i, geom_j, pose_j, kw = _lane_case(name, make_generator(90))
    dX = torch.randn(pose_i.shape[:-1] + (2, 7), generator=make_generator(91),
                     dtype=pose_i.dtype)
    runs = {}
    for mode in (0, 1, 2):
        with _lanes(mode), torch.no_grad():
            r = tg.growth_distance(geom_i, pose_i, geom_j, pose_j, **kw)
            _, *tangents = growth_distance_tangent(geom_i, pose_i, dX, geom_j, pose_j, **kw)
            with general_kernel_path():  # the flat solve (tg_gd_solve)
                flat = tg.growth_distance(geom_i, pose_i, geom_j, pose_j, **kw)
        runs[mode] = [getattr(r, f) for f in FIELDS + ("status", "iterations", "residual")]
        runs[mode] += tangents + [getattr(flat, f) for f in FIELDS + ("status", "iterations")]
    for mode in (1, 2):
        for a, b in zip(runs[0], runs[mode]):
            assert torch.equal(a, b)
    status, iterations = runs[0][5], runs[0][6]
    if name == "needle-high-p":  # pairs that needed the continuation in p ran beside others
        assert bool((iterations > 40).any()) and bool((iterations < 10).any())
    if name in ("compounds", "compounds-mixed-p"):
        assert int((status == SolverStatus.DEGENERATE).sum()) == 1
    if name == "compounds-capped":
        assert bool((status == SolverStatus.MAX_ITERATIONS).any())


@pytest.mark.parametrize("dtype", [F64, F32])
def test_an_empty_batch_gives_empty_results_on_every_path(dtype):
    """No pairs: empty values, empty gradients and tangents, on the one-call kernel and its
    backward, the posed kernel and the general path (forward mode), with a compound too."""
    from torchgpe.contact.growth_distance import growth_distance_tangent
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0, learnable=True).to(dtype)
    pair = tg.SupportCompound([tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0),
                               tg.SupportGeometry.box([0.02, 0.03, 0.02], p=20.0)]).to(dtype)
    none = torch.zeros(0, 7, dtype=dtype)
    one = torch.tensor([0, 0, 0.2, 1, 0, 0, 0], dtype=dtype)
    with torch.no_grad():
        assert tg.growth_distance(box, none, box, none).sigma.shape == (0,)
        assert tg.growth_distance(pair, none, box, one).point.shape == (0, 2, 3)
    pose = none.clone().requires_grad_()
    r = tg.growth_distance(box, pose, box, one)
    (r.sigma.sum() + r.point.sum()).backward()
    assert pose.grad.shape == (0, 7) and float(box.vertices.grad.abs().sum()) == 0
    res, d_sigma, d_x, d_point = growth_distance_tangent(box, none, torch.zeros(0, 2, 7,
                                                                              dtype=dtype),
                                                         box, one)
    assert res.sigma.shape == (0,) and d_sigma.shape == (0, 2) and d_point.shape == (0, 2, 3)
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(none, torch.zeros_like(none))
        assert tg.growth_distance(box, dual, box, one).sigma.shape == (0,)
