"""Tracking: the motion prior's in-place update, the whitened model's invariance, both
trackers on readings the model makes itself, and the slipping-grasp scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.applications import GaussNewtonTracker, ParticleFilterTracker, whitened_model
from torchgpe.estimation import PriorTerm
from _problems import F64, XI_TRUE, reference_problem


@pytest.fixture(scope="module")
def problem():
    return reference_problem()


def test_prior_update_in_place_and_with_terms(problem):
    _, model, fp, gamma = problem
    term = PriorTerm(torch.zeros(3, dtype=F64), std=torch.ones(3, dtype=F64))
    m2 = model.with_terms([term])
    assert len(model.terms) == 0 and len(m2.terms) == 1
    assert m2.object_geometry is model.object_geometry and m2.sensor is model.sensor
    xi = torch.tensor([1e-3, 2e-3, 0.01], dtype=F64)
    before = float(m2(xi, fp, gamma).cost)
    term.update(xi, std=torch.full((3,), 0.5, dtype=F64))
    torch.testing.assert_close(m2(xi, fp, gamma).cost, model(xi, fp, gamma).cost)
    assert before > float(model(xi, fp, gamma).cost)
    term.update(torch.zeros(3, dtype=F64), precision=4 * torch.eye(3, dtype=F64))
    torch.testing.assert_close(term.sqrt_precision, 2 * torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="mean"):
        term.update(torch.zeros(2, dtype=F64), std=torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="positive definite"):
        term.update(torch.zeros(3, dtype=F64), precision=-torch.eye(3, dtype=F64))


def test_whitened_model_keeps_the_estimate(problem):
    """Whitening by s and dividing the penalties by s^2 divides the cost by s^2: the same
    minimiser."""
    _, model, fp, gamma = problem
    noisy = gamma + 0.02 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(2),
                                       dtype=F64)
    w = whitened_model(model, 0.05)
    xi = torch.tensor([1e-3, -5e-4, 0.02], dtype=F64)
    torch.testing.assert_close(w(xi, fp, noisy).cost, model(xi, fp, noisy).cost / 0.05 ** 2,
                               rtol=1e-6, atol=0)
    prior, bounds = pih.offset_prior()
    a = tg.make_estimator(model, prior, bounds=bounds)(fp, noisy,
                                                       generator=torch.Generator().manual_seed(0))
    b = tg.make_estimator(w, prior, bounds=bounds)(fp, noisy,
                                                   generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=2e-6)


@pytest.mark.parametrize("kind", ["gauss-newton", "particle-filter"])
def test_trackers_converge_on_model_readings(problem, kind):
    """Cycling through the three touches one sample at a time, from the prior's belief,
    each tracker ends near the truth; Gauss-Newton's covariance shrinks."""
    _, model, fp, gamma = problem
    w = whitened_model(model, 0.01)
    cov0 = torch.diag(torch.tensor([3e-3, 3e-3, math.radians(3.0)], dtype=F64) ** 2 / 3)
    Q = torch.diag(torch.tensor([2e-5, 2e-5, 2e-4], dtype=F64) ** 2)
    zero = torch.zeros(3, dtype=F64)
    if kind == "gauss-newton":
        tracker = GaussNewtonTracker(w, zero, cov0, Q, bounds=pih.offset_prior()[1])
    else:
        tracker = ParticleFilterTracker(w, zero, cov0, Q, num_particles=300,
                                        generator=torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)
    for i in range(30):
        t = i % 3
        g = gamma[t:t + 1] + 0.01 * torch.randn(1, 6, generator=gen, dtype=F64)
        r = tracker(fp[t:t + 1], g)
    err = tracker.xi - XI_TRUE[0]
    tol = (3e-4, math.radians(0.3)) if kind == "gauss-newton" else (1e-3, math.radians(1.0))
    assert float(err[:2].norm()) < tol[0] and abs(float(err[2])) < tol[1], err
    if kind == "gauss-newton":
        assert bool((torch.linalg.eigvalsh(r.covariance) > 0).all())
        assert bool((r.covariance.diagonal() < 0.05 * cov0.diagonal()).all())
        held = tracker.xi.clone()
        tracker.predict()
        assert torch.equal(tracker.xi, held)


def test_slip_scene_is_the_grasp_offset():
    mujoco = pytest.importorskip("mujoco")
    from torchgpe.datasets import slip

    spec = pih.rect_peg()
    m = mujoco.MjModel.from_xml_string(slip.slip_scene_xml(spec, np.zeros(3)))
    d = mujoco.MjData(m)
    q = np.array([0.9, 0.1, 0.3, 0.2])
    d.qpos[:7] = np.concatenate(([0.1, 0.2, 0.3], q / np.linalg.norm(q)))
    xi = np.array([2e-3, -1.5e-3, 0.05])
    d.qpos[7:10] = xi
    mujoco.mj_forward(m, d)
    ref = pih.peg_world_pose(spec, torch.as_tensor(xi), torch.as_tensor(d.qpos[:7].copy()))
    np.testing.assert_allclose(d.xpos[m.body("peg").id], ref[:3].numpy(), atol=1e-12)
    assert abs(abs(float(np.dot(d.xquat[m.body("peg").id], ref[3:].numpy()))) - 1) < 1e-12


def test_slip_sequence_slips_in_contact_only():
    pytest.importorskip("mujoco")
    from torchgpe.datasets import slip

    seq = slip.simulate_slip_sequence(pih.rect_peg(), np.array([1e-3, -1e-3, 0.01]))
    assert seq.gamma.shape == (len(seq.t), 6) and seq.xi.shape == (len(seq.t), 3)
    step = (seq.xi[1:] - seq.xi[:-1]).abs().amax(-1)
    near = torch.nn.functional.max_pool1d(seq.in_contact.double()[None, None], 11, 1, 5)[0, 0]
    free = (near[1:] == 0) & (near[:-1] == 0)  # 50 ms or more from any contact
    assert int(free.sum()) > 100
    assert float(step[free].max()) < 2e-5  # the grip holds out of contact (settling only)
    assert float((seq.xi.amax(0) - seq.xi.amin(0))[:2].max()) > 5e-4  # and slips in it


def test_tracker_arguments_are_checked(problem):
    _, model, _, _ = problem
    zero, eye = torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64)
    with pytest.raises(ValueError, match="covariance0"):
        GaussNewtonTracker(model, zero, -eye, 1e-8 * eye)
    with pytest.raises(ValueError, match="process_noise"):
        ParticleFilterTracker(model, zero, 1e-6 * eye, -eye)
    with pytest.raises(ValueError, match="xi0"):
        GaussNewtonTracker(model, torch.zeros(2, dtype=F64), eye, eye)
    with pytest.raises(ValueError, match="reading_std"):
        whitened_model(model, 0.0)
