"""The Laplace covariance without model mismatch: readings the model itself makes.

The rect peg model (p = 20) makes its own readings at a known offset (the closed-form
problems of ``tests/estimation/_problems.py``: touches bisected to gap 0, a known force in
the cone), 200 draws of Gaussian noise (0.02 on every channel) are added, and the model
whitens by that covariance. For the Gauss-Newton covariance ``(J^T J)^-1`` and for the
inverse of the exact cost Hessian (``cost_hessian``), it prints the fraction of truths
inside the 68% and 95% chi-square ellipsoids (3 dof) and the predicted against the
empirical standard deviations.

    python experiments/covariance_selfconsistent.py     # about 10 s
"""

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "estimation"))
from _problems import F64, XI_TRUE, make_model, synthetic_problem  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.estimation import cost_hessian  # noqa: E402


def main(draws: int = 200, std: float = 0.02):
    torch.set_num_threads(1)
    spec, model = make_model(covariance=torch.eye(6, dtype=F64) * std ** 2)
    fp, gamma = synthetic_problem(model, spec, XI_TRUE[0])
    noisy = gamma + std * torch.randn((draws,) + gamma.shape,
                                      generator=torch.Generator().manual_seed(11), dtype=F64)
    prior, bounds = pih.offset_prior()
    fps = fp.expand((draws,) + fp.shape)
    r = tg.make_estimator(model, prior, bounds=bounds, covariance=True)(
        fps, noisy, generator=torch.Generator().manual_seed(1))
    xi = r.xi.detach()
    e = (xi - XI_TRUE[0]).unsqueeze(-1)
    print("empirical std", [f"{v:.3g}" for v in (e.squeeze(-1).pow(2).mean(0).sqrt()).tolist()])
    hessian = torch.linalg.inv(cost_hessian(model, xi, fps, noisy))
    for name, cov in (("J^T J (the estimator's)", r.covariance), ("exact Hessian", hessian)):
        d2 = (e * torch.linalg.solve(cov, e)).sum((-1, -2))
        std_pred = cov.median(0).values.diagonal().sqrt().tolist()
        print(f"{name}: inside 68% {float((d2 <= 3.5059).double().mean()):.2f}, inside 95% "
              f"{float((d2 <= 7.8147).double().mean()):.2f}, predicted std "
              f"{[f'{v:.3g}' for v in std_pred]}")


if __name__ == "__main__":
    main()
