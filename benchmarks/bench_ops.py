"""Benchmark: what the ops seam costs, per call and for one differentiable pair.

Every compiled kernel is a ``torch.library`` op (``torchgpe/ops``), defined in Python
around the C library built at install time. This measures, in one process and in
alternating rounds (the median of each round's median):

- **per call**: a no-op called as a plain Python function, as a Python-registered op
  (``torch.library``, the way ``torchgpe/ops`` defines them) and as a C++ op registered
  with ``TORCH_LIBRARY`` (``torch.utils.cpp_extension.load_inline``, built here; skipped
  with ``--quick`` or without a C++ compiler);
- **one pair** (box against hexagonal prism, p = 20, float64, one thread),
  ``f(pose_i, pose_j).sum().backward()``: a trivial ``autograd.Function`` of the same
  call (two poses in, one value out), ``growth_distance`` as shipped (its derivative rule
  applied as an ``autograd.Function`` around ``torchgpe::gd_pairs`` and
  ``torchgpe::gd_pairs_vjp``), and the op called through the dispatcher, where the same
  rule is registered with ``torch.library.register_autograd``;
- **one pair, forward only** (no grad): ``growth_distance`` as shipped (its CPU kernel
  called directly outside graph capture) and the op through the dispatcher.

    python benchmarks/bench_ops.py           # about a minute (+ 30 s for the C++ build)
    python benchmarks/bench_ops.py --quick   # shorter rounds, no C++ build

Writes ``experiments/results/bench_ops.{csv,md}``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import torchgpe as tg
from torchgpe import _kernels
import importlib
gdm = importlib.import_module("torchgpe.contact.growth_distance")
from _results import write_results
from bench_vs_dgd import _Trivial, make_problem

_CPP = r"""
#include <torch/extension.h>
at::Tensor noop_cpu(const at::Tensor& a) { return a; }
TORCH_LIBRARY(tgbench, m) { m.def("noop(Tensor(a) a) -> Tensor(a)"); }
TORCH_LIBRARY_IMPL(tgbench, CPU, m) { m.impl("noop", &noop_cpu); }
"""


def per_call(fn, seconds: float) -> float:
    """Median microseconds per call over batches of calls lasting about ``seconds``."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds / 10:
        fn()
        n += 1
    n = max(n, 10)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return float(np.median(times)) * 1e6


def alternate(fns: dict, seconds: float, rounds: int) -> dict:
    t = np.array([[per_call(f, seconds / rounds) for f in fns.values()] for _ in range(rounds)])
    return dict(zip(fns, np.median(t, 0)))


def python_noop_op():
    lib = torch.library.Library("tgbenchpy", "DEF")
    lib.define("noop(Tensor(a) a) -> Tensor(a)")
    lib.impl("noop", lambda a: a, "CPU")
    return lib, torch.ops.tgbenchpy.noop.default


def cpp_noop_op():
    """The C++ no-op, or None with the reason it could not be built."""
    from torch.utils.cpp_extension import load_inline

    try:
        load_inline("tgbench_noop", cpp_sources=_CPP, is_python_module=False, verbose=False)
    except Exception as err:  # no compiler, no ninja: the row says why
        return None, f"not built: {type(err).__name__}"
    return torch.ops.tgbench.noop.default, "built"


def pair_args(box, hexa, a, b):
    V_i, raw_i, p_i, c_i, _, _ = gdm._raw_body(box)
    V_j, raw_j, p_j, c_j, _, _ = gdm._raw_body(hexa)
    return (a, b, V_i, raw_i, p_i, c_i, V_j, raw_j, p_j, c_j, None, [1], 1e-9,
            gdm._params(torch.float64, 50, 1e-10))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short rounds, no C++ build")
    ap.add_argument("--seconds", type=float, default=6.0, help="seconds per measurement")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    assert _kernels.available(), _kernels.unavailable_reason()
    torch.set_num_threads(1)
    seconds = 1.0 if args.quick else args.seconds
    x = torch.zeros(3)

    def py_noop(t):
        return t

    lib, py_op = python_noop_op()
    cpp_op, cpp_note = (None, "skipped (--quick)") if args.quick else cpp_noop_op()
    calls = {"a Python function": lambda: py_noop(x), "a Python-registered op": lambda: py_op(x)}
    if cpp_op is not None:
        calls["a C++ op (TORCH_LIBRARY)"] = lambda: cpp_op(x)
    overhead = alternate(calls, seconds, args.rounds)

    box, hexa, pose_i, pose_j = make_problem(1, torch.float64, 20.0)
    for body in (box, hexa):
        body.vertices.requires_grad_(False)
        body.p.requires_grad_(False)
    a, b = pose_i.detach().requires_grad_(), pose_j.detach().requires_grad_()
    op_args = pair_args(box, hexa, a, b)

    def shipped():
        tg.growth_distance(box, a, hexa, b).sigma.sum().backward()

    def trivial():
        _Trivial.apply(a, b).sum().backward()

    def through_dispatcher():
        torch.ops.torchgpe.gd_pairs.default(*op_args)[1][0].sum().backward()

    def forward_shipped():
        with torch.no_grad():
            tg.growth_distance(box, pose_i, hexa, pose_j)

    no_grad_args = pair_args(box, hexa, pose_i, pose_j)

    def forward_op():
        torch.ops.torchgpe.gd_pairs.default(*no_grad_args)

    pair = alternate({"trivial": trivial, "shipped": shipped, "registered": through_dispatcher,
                      "forward": forward_shipped, "forward_op": forward_op}, seconds,
                     args.rounds)
    rows = [dict(call=name, us=us, vs=us / overhead["a Python function"], kind="per call")
            for name, us in overhead.items()]
    triv = pair["trivial"]
    rows += [
        dict(call="a trivial autograd.Function (two poses in, one value out)", us=triv, vs=1.0,
             kind="one pair, fwd + backward"),
        dict(call="growth_distance (the rule: an autograd.Function around the ops)",
             us=pair["shipped"], vs=pair["shipped"] / triv, kind="one pair, fwd + backward"),
        dict(call="torchgpe::gd_pairs through the dispatcher (the rule by register_autograd)",
             us=pair["registered"], vs=pair["registered"] / triv,
             kind="one pair, fwd + backward"),
        dict(call="growth_distance, no grad (its CPU kernel called directly)",
             us=pair["forward"], vs=pair["forward"] / triv, kind="one pair, forward"),
        dict(call="torchgpe::gd_pairs through the dispatcher, no grad", us=pair["forward_op"],
             vs=pair["forward_op"] / triv, kind="one pair, forward"),
    ]
    for r in rows:
        print(f"{r['kind']:>26}: {r['call']}: {r['us']:.1f} us ({r['vs']:.2f}x)")
    del lib
    write_results(
        args.out, "bench_ops" + ("_quick" if args.quick else ""), rows,
        [("measured", "kind", "s"), ("call", "call", "s"), ("us", "us", ".1f"),
         ("/ first row of its kind", "vs", ".2f")],
        preamble=(f"The ops seam's costs, one thread, float64, alternating rounds in one "
                  f"process (median of {args.rounds} rounds' medians); the C++ op: "
                  f"{cpp_note}. One pair: box against hexagonal prism, p = 20, "
                  "`f(pose_i, pose_j).sum().backward()`. torch "
                  f"{torch.__version__}."))


if __name__ == "__main__":
    main()
