"""The MuJoCo peg-in-hole data: scenes, guarded touches, reproducibility, nominal model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih

mujoco = pytest.importorskip("mujoco")


@pytest.mark.parametrize("make, n_vertices, n_pieces", [(pih.rect_peg, 8, 4), (pih.hex_peg, 12, 6)])
def test_specs(make, n_vertices, n_pieces):
    spec = make()
    assert spec.peg_vertices.shape == (n_vertices, 3)
    assert len(spec.hole_pieces) == n_pieces and len(spec.touches) == 3
    model = pih.nominal_model(spec, p=20.0)
    assert model.num_contacts == n_pieces and model.num_measurements == 6


@pytest.mark.parametrize("make", [pih.rect_peg, pih.hex_peg])
def test_guarded_touches_settle_in_contact(make):
    spec = make()
    xi = np.array([2e-3, -1e-3, math.radians(2.0)])
    gamma, settled, commanded, ncon = pih.simulate_touches(spec, xi)
    assert gamma.shape == (3, 6) and settled.shape == (3, 7) and commanded.shape == (3, 7)
    assert (ncon >= 1).all() and np.isfinite(gamma).all()
    force = np.linalg.norm(gamma[:, :3], axis=1)
    assert ((force > 5.0) & (force < 25.0)).all()  # held at about 10 N after the 20 N trigger
    # the weld is compliant but stiff: settled and commanded differ by well under a mm
    assert np.abs(settled[:, :3] - commanded[:, :3]).max() < 5e-4
    # the reading is explained by the sharp-geometry contact: the force points up (world)
    R = np.stack([tg.quaternion_to_matrix(torch.as_tensor(q)).numpy() for q in settled[:, 3:]])
    f_world = -np.einsum("tij,tj->ti", R, gamma[:, :3])  # minus the reading: env on peg
    assert (f_world[:, 2] > 0.9 * force).all()


def test_datasets_are_reproducible_and_noise_is_seeded():
    spec = pih.rect_peg()
    a = pih.generate_datasets(spec, 2, seed=3)
    b = pih.generate_datasets(spec, 2, seed=3)
    torch.testing.assert_close(a.gamma, b.gamma, rtol=0, atol=0)
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=0)
    assert bool((a.xi[:, :2].abs() <= pih.MAX_SHIFT).all())
    assert bool((a.xi[:, 2].abs() <= math.radians(pih.MAX_ANGLE_DEG)).all())
    n1 = a.noisy_gamma(0.1, torch.Generator().manual_seed(0))
    n2 = a.noisy_gamma(0.1, torch.Generator().manual_seed(0))
    torch.testing.assert_close(n1, n2, rtol=0, atol=0)
    assert 0.05 < float((n1 - a.gamma).std()) < 0.15
    # the estimators' prior never shares the truth's random stream
    prior, _ = pih.offset_prior()
    assert not torch.equal(prior((2,), torch.Generator().manual_seed(3)), a.xi)


def test_fit_polytope_support_error_is_bounded():
    spec = pih.hex_peg()
    p = 150.0
    body = tg.SupportGeometry.fit_polytope(torch.as_tensor(spec.peg_vertices), p)
    x = tg.geometry.fibonacci_sphere(2000)
    sharp = (x @ torch.as_tensor(spec.peg_vertices).T).amax(-1)
    ratio = body.support(x) / sharp
    bound = 6 ** (1 / (2 * p))  # k_max = 6 vertices on the hexagonal faces
    assert float(ratio.max()) <= bound + 1e-9 and float(ratio.min()) >= 1 / bound - 1e-9
