"""plan_next_touch: the predicted stops against the bisection of simulate_readings, the
predicted posterior against an independent forward-AD Jacobian, mixtures over samples,
batch consistency and bad input."""

from __future__ import annotations

import math

import pytest
import torch

import torchgpe as tg
from torchgpe.applications import TouchPlan, plan_next_touch
from torchgpe.estimation import model_jacobian

trimesh = pytest.importorskip("trimesh")

F64 = torch.float64
NOMINAL = torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0], dtype=F64)
DOWN = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
LIM = torch.tensor([3e-3, 3e-3, math.radians(3.0)], dtype=F64)
PRIOR = (torch.zeros(3, dtype=F64), torch.diag(LIM ** 2 / 3))


def _floor_model(**kwargs):
    peg = trimesh.creation.box((0.03, 0.02, 0.06))
    return tg.ContactModel.from_meshes(peg, "floor", tg.PlanarGraspOffset(NOMINAL), **kwargs)


def _candidates():
    def pose(tx, ty, z=0.15):
        q = tg.axis_angle_to_quaternion(torch.tensor([tx, ty, 0.0], dtype=F64))
        return torch.cat((torch.tensor([0.0, 0.0, z], dtype=F64), q))

    return torch.stack([pose(0.3, 0.1), pose(-0.3, 0.2), pose(0.1, -0.4), pose(0.0, 0.0),
                        pose(0.2, 0.0, 0.40)])  # the last starts 0.4 m up: out of reach


def test_stops_agree_with_the_guarded_move_of_simulate_readings():
    """At every sigma point, the predicted touch is where simulate_readings' scan and
    bisection stops (1e-9 m), and the far candidate touches nothing within travel."""
    model = _floor_model()
    plan = plan_next_touch(model, PRIOR, _candidates(), DOWN, noise_std=1e-3, travel=0.3)
    S = plan.samples.shape[0]
    assert plan.samples.shape == (7, 3) and plan.hit.shape == (5, S)
    for k in range(4):
        sim = tg.simulate_readings(model, plan.samples, _candidates()[k].expand(S, 1, 7),
                                   approach=DOWN, travel=0.3)
        torch.testing.assert_close(plan.contact_frame_poses[k], sim.frame_poses[:, 0],
                                   rtol=0, atol=1e-9)
        assert bool(plan.hit[k].all())
    assert bool(plan.converged.all())
    assert not bool(plan.hit[4].any())
    assert float(plan.contact_probability[4]) == 0.0
    assert float(plan.information_gain[4]) == 0.0
    assert int(plan.order[-1]) == 4  # scored, ranked last, not dropped
    torch.testing.assert_close(plan.covariance[4], PRIOR[1])


@pytest.mark.parametrize("stop_evidence", [False, True])
def test_posterior_is_the_bayes_update_with_an_independent_jacobian(stop_evidence):
    """Each sample's posterior (Sigma^-1 + J^T J / s^2)^-1 with J from forward-mode AD
    through the model's forward (the reference path), at the predicted touch and reading;
    the gain is half the log-determinant ratio, averaged with the sigma points' weights.
    With the stop's evidence, J also has the penetration rows, read just inside the touch
    (where the touching pair's row is live)."""
    from torchgpe.applications.active_touch import _INSIDE

    model = _floor_model()
    std = 2e-3
    frames = _candidates()[:3]
    plan = plan_next_touch(model, PRIOR, frames, DOWN, noise_std=std, force=7.0, travel=0.3,
                           stop_evidence=stop_evidence)
    Sigma = PRIOR[1]
    n, m = model.num_measurements, model.num_contacts
    for k in range(3):
        gains, posts = [], []
        for s in range(plan.samples.shape[0]):
            xi = plan.samples[s]
            fp = plan.contact_frame_poses[k, s][None]
            feats = model.contacts(xi, fp)
            pair = int(feats.sigma.flatten().argmin())
            f = torch.zeros(1, 3 * model.num_contacts, dtype=F64)
            f[0, 3 * pair] = 7.0
            gamma = tg.simulate_readings(model, xi, fp, forces=f).gamma
            if stop_evidence:
                inside = fp.clone()
                inside[:, :3] += _INSIDE * 0.3 * DOWN
                _, J = model_jacobian(model, xi, inside, gamma, method="forward-ad")
                assert bool((J[n:n + m].abs().sum(-1) > 0).any())  # the touching pair's row
                Jr = J[:n + m] / std
            else:
                _, J = model_jacobian(model, xi, fp, gamma, method="forward-ad")
                Jr = J[:n] / std
            post = torch.linalg.inv(torch.linalg.inv(Sigma) + Jr.T @ Jr)
            posts.append(post)
            gains.append(0.5 * (torch.logdet(Sigma) - torch.logdet(post)))
        w = plan.weights
        torch.testing.assert_close(plan.information_gain[k], (w * torch.stack(gains)).sum(),
                                   rtol=1e-6, atol=0)
        torch.testing.assert_close(plan.covariance[k],
                                   (w[:, None, None] * torch.stack(posts)).sum(0),
                                   rtol=1e-6, atol=1e-14)
    assert torch.equal(plan.order, torch.argsort(plan.information_gain, descending=True))


def test_a_batch_of_candidates_scores_as_each_alone_and_samples_count_by_weight():
    """Nothing is lost to a batch: each candidate alone gets the same scores; samples
    (e.g. particles) that miss count as no contact, in proportion."""
    model = _floor_model()
    frames = _candidates()
    full = plan_next_touch(model, PRIOR, frames, DOWN, noise_std=1e-3, travel=0.3)
    for k in range(frames.shape[0]):
        one = plan_next_touch(model, PRIOR, frames[k:k + 1], DOWN, noise_std=1e-3, travel=0.3)
        torch.testing.assert_close(one.information_gain[0], full.information_gain[k],
                                   rtol=1e-10, atol=1e-12)
    # particles: half start out of reach of a short travel
    particles = torch.stack([torch.zeros(3, dtype=F64)] * 2 + [PRIOR[1].diagonal().sqrt()] * 2)
    stop = float(frames[3, 2] - full.contact_frame_poses[3, 0, 2])
    low = frames[3:4].clone()
    plan = plan_next_touch(model, particles, low, DOWN, noise_std=1e-3, travel=stop + 1e-4)
    hits = [bool(tg.simulate_readings(model, p, low, approach=DOWN,
                                      travel=stop + 1e-4).gaps.min() <= 1e-6)
            for p in particles]
    assert 0 < sum(hits) < 4  # mixed: some particles touch within the travel, some not
    assert float(plan.contact_probability[0]) == pytest.approx(sum(hits) / 4)
    assert isinstance(plan, TouchPlan) and plan.best in range(1)


def test_trace_criterion_and_estimation_result_belief():
    model = _floor_model()
    frames = _candidates()[:3]
    res = tg.EstimationResult(xi=PRIOR[0], forces=torch.zeros(1, 3), cost=torch.zeros(()),
                              status=torch.zeros((), dtype=torch.int64),
                              iterations=torch.zeros((), dtype=torch.int64),
                              start_costs=torch.zeros(1), covariance=PRIOR[1])
    a = plan_next_touch(model, res, frames, DOWN, noise_std=1e-3, travel=0.3,
                        criterion="trace")
    b = plan_next_touch(model, PRIOR, frames, DOWN, noise_std=1e-3, travel=0.3,
                        criterion="trace", weights=1.0 / PRIOR[1].diagonal())
    torch.testing.assert_close(a.score, b.score)
    reduction = (PRIOR[1].diagonal() - a.covariance.diagonal(dim1=-2, dim2=-1)) \
        / PRIOR[1].diagonal()
    torch.testing.assert_close(a.score, reduction.sum(-1), rtol=1e-9, atol=1e-12)


def test_bad_input_is_named():
    model = _floor_model()
    frames = _candidates()
    cases = [
        (dict(candidates=frames[:, :6]), "candidates"),
        (dict(candidates=frames[:0]), "candidates is empty"),
        (dict(candidates=frames[None]), "candidates must have shape"),
        (dict(belief=(PRIOR[0], -PRIOR[1])), "positive semi-definite"),
        (dict(belief=(PRIOR[0], PRIOR[1] + torch.triu(torch.ones(3, 3, dtype=F64), 1))),
         "not symmetric"),
        (dict(belief=(PRIOR[0][:2], PRIOR[1])), "belief covariance must have shape"),
        (dict(belief=PRIOR[0][None].expand(4, 3)), "all equal"),
        (dict(approach=torch.zeros(3, dtype=F64)), "approach"),
        (dict(approach=torch.ones(2, 3, dtype=F64)), "approach"),
        (dict(noise_std=None), "noise_std"),
        (dict(noise_std=-1.0), "noise_std"),
        (dict(criterion="entropy"), "criterion"),
        (dict(force=0.0), "force"),
    ]
    for change, match in cases:
        kwargs = dict(belief=PRIOR, candidates=frames, approach=DOWN, noise_std=1e-3)
        kwargs.update(change)
        with pytest.raises(ValueError, match=match):
            plan_next_touch(model, kwargs.pop("belief"), kwargs.pop("candidates"),
                            kwargs.pop("approach"), **kwargs)
    with pytest.raises(TypeError, match="belief"):
        plan_next_touch(model, "prior", frames, DOWN, noise_std=1e-3)
    with pytest.raises(TypeError, match="stop_evidence"):
        plan_next_touch(model, PRIOR, frames, DOWN, noise_std=1e-3, stop_evidence=1)
    whitened = _floor_model(covariance=1e-6 * torch.eye(6, dtype=F64))
    with pytest.raises(ValueError, match="noise_std"):
        plan_next_touch(whitened, PRIOR, frames, DOWN, noise_std=1e-3)
    plan_next_touch(whitened, PRIOR, frames[:1], DOWN, travel=0.3)  # whitened: no noise_std
