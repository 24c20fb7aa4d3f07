"""Shared test helpers: seeded generators, random poses and bodies (no global state)."""

from __future__ import annotations

import contextlib

import pytest
import torch

import torchgpe as tg

DTYPES = (torch.float32, torch.float64)
BATCH_SHAPES = ((), (1,), (20,), (3, 4))


@contextlib.contextmanager
def reference_path():
    """Route every solver to its pure-PyTorch path (as on a GPU, or without the build)."""
    from torchgpe import _kernels

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_kernels, "_lib", None)
        mp.setattr(_kernels, "_tried", True)
        yield


@contextlib.contextmanager
def general_kernel_path():
    """Route growth_distance past its one-call pairs kernel to the general path: flat pairs
    set up by tensor ops, the batch solve kernel and GrowthDistance's autograd rules."""
    import importlib

    module = importlib.import_module("torchgpe.contact.growth_distance")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(module, "_on_kernel", lambda *args, **kwargs: None)
        yield


def make_generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_pose(shape, gen, *, scale=1.0, offset=(0.0, 0.0, 0.0), dtype=torch.float64):
    pos = scale * torch.randn(tuple(shape) + (3,), generator=gen, dtype=dtype)
    pos = pos + torch.tensor(offset, dtype=dtype)
    return torch.cat((pos, tg.random_quaternion(tuple(shape), generator=gen, dtype=dtype)), -1)


def random_body(gen, *, n=10, p=8.0, elongation=(1.0, 1.0, 1.0), dtype=torch.float64, **kw):
    """Hull of ``n`` random points on an (elongated) sphere, centred at the origin."""
    pts = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    pts = pts / pts.norm(dim=-1, keepdim=True) * torch.tensor(elongation, dtype=torch.float64)
    pts = pts - pts.mean(0)
    return tg.SupportGeometry.from_points(pts.to(dtype), p, center="centroid", **kw)
