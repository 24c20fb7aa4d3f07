"""Independent references for the growth distance: a cvxpy convex program and an LP.

For centred bodies A (pose i) and B (pose j) the growth distance is the gauge of the
Minkowski difference K = R_i A - R_j B at e = c_j - c_i, and by polar duality

    sigma = max_x  e.x   s.t.  h_A(R_i^T x) + h_B(-R_j^T x) <= 1,

a convex program in x whose optimiser is the (scaled) contact normal. With the Lagrange
multiplier lambda = sigma, the envelope theorem gives the gradients
    d sigma / d c_j = x*,   d sigma / d theta = -sigma * d/dtheta [h_A(R_i^T x*) + h_B(-R_j^T x*)].
Nothing here calls the torch Newton solver.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np


def np_support(V, p, x):
    """h, s, dh/dV, dh/dp of eq. 4 for centred vertices V (n x 3), in NumPy."""
    a = np.maximum(V @ x, 0.0)
    M = a.max()
    h = M * np.sum((a / M) ** p) ** (1.0 / p)
    u = a / h
    w = u ** (p - 1)
    with np.errstate(divide="ignore"):
        lu = np.where(u > 0, np.log(np.where(u > 0, u, 1.0)), 0.0)
    dh_dp = h / p * np.sum(u ** p * lu)
    return h, w @ V, np.outer(w, x), dh_dp


def reference_growth_distance(Vi, pi, Ri, ci, Vj, pj, Rj, cj):
    """Solve the dual convex program with Clarabel; returns a dict of features and grads."""
    e = cj - ci
    x = cp.Variable(3)
    Ai, Aj = Vi @ Ri.T, Vj @ Rj.T  # rows: world-frame vertex vectors
    pn = lambda A, p: cp.pnorm(cp.pos(A @ x), p, approx=False)  # exact power cones  # noqa: E731
    cons = [pn(Ai, pi) + pn(-Aj, pj) <= 1]
    prob = cp.Problem(cp.Maximize(e @ x), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == cp.OPTIMAL, prob.status
    xs = np.asarray(x.value)
    sigma = float(e @ xs)
    n = xs / np.linalg.norm(xs)
    hi, si, dhi_dV, dhi_dp = np_support(Vi, pi, Ri.T @ n)
    hj, sj, dhj_dV, dhj_dp = np_support(Vj, pj, -Rj.T @ n)
    scale = 1.0 / (hi + hj)  # x* = n / h_K(n)
    return dict(
        sigma=sigma, normal=n,
        witness_i=ci + Ri @ si, witness_j=cj + Rj @ sj,
        d_ci=-xs, d_cj=xs,
        d_Vi=-sigma * dhi_dV * scale, d_Vj=-sigma * dhj_dV * scale,
        d_pi=-sigma * dhi_dp * scale, d_pj=-sigma * dhj_dp * scale,
    )


def polytope_growth_distance(Vi, Ri, ci, Vj, Rj, cj):
    """Growth distance of the sharp polytopes (p -> infinity), as an LP."""
    e = cj - ci
    x, ti, tj = cp.Variable(3), cp.Variable(), cp.Variable()
    cons = [Vi @ Ri.T @ x <= ti, -(Vj @ Rj.T) @ x <= tj, ti + tj <= 1]
    prob = cp.Problem(cp.Maximize(e @ x), cons)
    prob.solve(solver=cp.HIGHS)
    assert prob.status == cp.OPTIMAL, prob.status
    return float(prob.value)
