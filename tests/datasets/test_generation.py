"""Batched dataset generation: one result whichever executor runs it, bit for bit."""

from __future__ import annotations

import concurrent.futures as cf

import numpy as np
import pytest
import torch

from torchgpe.datasets import peg_in_hole as pih
from torchgpe.datasets.generation import chunks, map_tasks

mujoco = pytest.importorskip("mujoco")

FIELDS = ("xi", "gamma", "gripper_poses", "commanded", "num_contacts")


def _square_plus(x, y):  # a module-level (picklable) task
    return x * x + y


def _assert_same(a, b):
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_map_tasks_keeps_the_order_on_every_executor():
    args = [(i, 0.5) for i in range(7)]
    expected = [i * i + 0.5 for i in range(7)]
    assert map_tasks(_square_plus, args, executor="serial") == expected
    assert map_tasks(_square_plus, args, executor="process", max_workers=2) == expected
    with cf.ThreadPoolExecutor(3) as pool:
        assert map_tasks(_square_plus, args, executor=pool, progress=True) == expected


def test_chunks_cover_the_range():
    assert [list(r) for r in chunks(5, 2)] == [[0, 1], [2, 3], [4]]


def test_process_pool_datasets_are_bitwise_the_serial_ones():
    spec = pih.rect_peg()
    a = pih.generate_datasets(spec, 3, seed=5, executor="serial")
    b = pih.generate_datasets(spec, 3, seed=5, executor="process", max_workers=2,
                              chunk_size=2)
    _assert_same(a, b)


def test_ray_datasets_are_bitwise_the_local_ones():
    ray = pytest.importorskip("ray")
    spec = pih.hex_peg()
    local = pih.generate_datasets(spec, 3, seed=2, executor="process", max_workers=2,
                                  chunk_size=1)
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = pih.generate_datasets(spec, 3, seed=2, executor="ray", chunk_size=1)
    finally:
        if started:
            ray.shutdown()
    _assert_same(local, remote)


def test_bad_arguments_are_named():
    spec = pih.rect_peg()
    with pytest.raises(ValueError, match="executor"):
        pih.generate_datasets(spec, 2, executor="cluster")
    with pytest.raises(ValueError, match="max_workers"):
        map_tasks(_square_plus, [(1, 2)], max_workers=0)
    with pytest.raises(ValueError, match="chunk_size"):
        pih.generate_datasets(spec, 2, chunk_size=0)
    with pytest.raises(ValueError, match="n must"):
        pih.generate_datasets(spec, 0)


def test_a_failing_task_raises_in_the_caller():
    with pytest.raises(TypeError):
        map_tasks(_square_plus, [(1, 2), ("a", 2)], executor="process", max_workers=2)


@pytest.mark.parametrize("make", [pih.rect_peg, pih.hex_peg])
def test_perturbed_peg(make):
    nominal = make()
    scale, clearance = (1.08, 0.93, 1.1), 1.6e-3
    true = pih.perturbed_peg(nominal, scale, clearance)
    np.testing.assert_allclose(true.peg_vertices, nominal.peg_vertices * np.array(scale),
                               rtol=0, atol=1e-15)
    np.testing.assert_array_equal(true.planning_vertices, nominal.peg_vertices)
    # the opening is the peg's cross-section grown by the clearance: every edge of the
    # opening is parallel to a side of the peg, ``clearance`` outside it
    if make is pih.rect_peg:
        a, b = true.peg_vertices[:, 0].max(), true.peg_vertices[:, 1].max()
        assert true.hole_pieces[0][:, 0].min() - a == pytest.approx(clearance, abs=1e-15)
        assert true.hole_pieces[2][:, 1].min() - b == pytest.approx(clearance, abs=1e-15)
    else:
        ring = true.peg_vertices[:6, :2]
        inner = np.stack([piece[0, :2] for piece in true.hole_pieces])
        for k in range(6):
            edge = ring[(k + 1) % 6] - ring[k]
            normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)
            for corner in (inner[k], inner[(k + 1) % 6]):
                assert (corner - ring[k]) @ normal == pytest.approx(clearance, abs=1e-15)
    gamma, _, _, ncon = pih.simulate_touches(true, np.array([2e-3, -2e-3, 0.04]))
    assert (ncon >= 1).all() and np.isfinite(gamma).all()
    with pytest.raises(ValueError, match="scale"):
        pih.perturbed_peg(nominal, (2.0, 1.0, 1.0), clearance)
    with pytest.raises(ValueError, match="clearance"):
        pih.perturbed_peg(nominal, scale, -1e-3)


def test_a_failed_simulation_is_named_or_skipped_without_losing_the_batch():
    """A touch that finds no contact (guarded moves capped at 8 mm here) fails its own
    dataset only: "raise" names it after the batch ran, "skip" keeps the others, each
    bitwise what it would be alone, and says which offsets they are."""
    import dataclasses

    short = dataclasses.replace(pih.rect_peg(), max_travel=0.008)
    with pytest.raises(RuntimeError, match=r"3 of 6 simulated datasets failed; the first, "
                                           r"dataset 0 .*made no contact"):
        pih.generate_datasets(short, 6, seed=0)
    with pytest.warns(RuntimeWarning, match="skipped 3 of 6"):
        kept = pih.generate_datasets(short, 6, seed=0, on_failure="skip", executor="process",
                                     max_workers=2, chunk_size=2)
    assert kept.index.tolist() == [1, 3, 4]
    full = pih.generate_datasets(pih.rect_peg(), 6, seed=0, executor="serial")
    assert torch.equal(kept.xi, full.xi[kept.index])
    alone = pih.simulate_touches(short, kept.xi[1].numpy())
    assert torch.equal(kept.gamma[1], torch.as_tensor(alone[0]))
    with pytest.raises(ValueError, match="on_failure"):
        pih.generate_datasets(short, 2, on_failure="ignore")
    with pytest.raises(RuntimeError, match="2 of 2"):  # all failed: nothing to keep
        pih.generate_datasets(dataclasses.replace(short, max_travel=0.004), 2, seed=0,
                              on_failure="skip")
