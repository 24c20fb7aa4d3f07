"""Benchmark: the compiled-kernel mechanisms, measured on this project's own kernel.

Candidates: plain C built at install time and called through ctypes (what
torchgpe ships), numba (``njit(cache=True)``, ``prange``), and the two PyTorch routes, a
``torch.library.custom_op`` around the same C call and a ``torch.utils.cpp_extension``
JIT build. For each it measures what a user pays:

- **build / first call**: the install-time compile of torchgpe's C sources (gcc, the
  flags of setup.py); numba's cold JIT of the growth-distance port (empty cache, in a fresh
  process) and its cached load; the ``cpp_extension.load_inline`` build of a one-line
  ``at::parallel_for`` op (a lower bound for a real extension);
- **speed**: the direct growth-distance solve (no continuation in p), box vs hexagonal
  prism, p = 20, batch 16384, float64, 1 and 2 threads: the C kernel (``tg_gd_solve``)
  and numba's line-for-line port (``_numba_gd.py``), with the same inputs in the same run;
- **call overhead**: one pair through ``growth_distance``'s ctypes call against the same
  call registered as a ``torch.library.custom_op``.

    python benchmarks/bench_kernel_mechanisms.py          # about a minute
    python benchmarks/bench_kernel_mechanisms.py --quick  # smaller batch, no cpp_extension

Needs ``numba`` (and ``ninja`` plus a C++ compiler for the cpp_extension row, else that row
says why it was skipped). Writes ``experiments/results/bench_kernel_mechanisms.{csv,md}``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import torchgpe as tg
from torchgpe import _kernels
from _results import write_results

HERE = Path(__file__).parent
ROOT = HERE.parent


def best_of(fn, repeats: int) -> float:
    fn()
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def c_build_seconds() -> float:
    """gcc on torchgpe's kernel sources with setup.py's flags (one shared library)."""
    srcs = [str(ROOT / "torchgpe" / s) for s in _kernels.SOURCES if s.endswith(".c")]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(["gcc", "-shared", "-fPIC", "-O3", "-std=c99", "-fno-math-errno",
                        *srcs, "-o", os.path.join(tmp, "k.so"), "-lm", "-lpthread"],
                       check=True)
        return time.perf_counter() - t0


C_CHILD = """
import ctypes, time
t0 = time.perf_counter()
lib = ctypes.CDLL({path!r})
lib.tg_source_digest.restype = ctypes.c_char_p
lib.tg_source_digest()
print(time.perf_counter() - t0)
"""


def c_first_call() -> float:
    """Seconds to load the installed library and read its digest, in a fresh process."""
    code = C_CHILD.format(path=str(_kernels._library_path()))
    return min(float(subprocess.run([sys.executable, "-c", code], check=True,
                                    capture_output=True, text=True).stdout)
               for _ in range(3))


NUMBA_CHILD = """
import sys, time
sys.path.insert(0, {here!r})
t0 = time.perf_counter()
import numpy as np
import _numba_gd as nb
t1 = time.perf_counter()
V = np.array([[1.0, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1], [1, 1, -1], [-1, 1, -1],
              [1, -1, -1], [-1, -1, -1]]) * 0.03
R = np.eye(3)[None].repeat(2, 0).copy()
d = np.array([[1.0, 0, 0], [0, 1.0, 0]])
prm = np.array([1e-12, 1e-13, 1e-4, 0.25, 4.0, 50.0, 50.0])
x, s, it, st = np.empty((2, 3)), np.empty(2), np.empty(2, np.int64), np.empty(2, np.int64)
nb.solve_batch(d, R, V, 20.0, R, V, 20.0, prm, x, s, it, st)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def numba_first_call(cache_dir: str) -> tuple[float, float]:
    """(import, first solve) seconds in a fresh process with the given cache folder."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", NUMBA_CHILD.format(here=str(HERE))], env=env,
                         check=True, capture_output=True, text=True).stdout.split()
    return float(out[0]), float(out[1])


CPP_SRC = """
#include <torch/extension.h>
#include <ATen/Parallel.h>
torch::Tensor scale2(torch::Tensor x) {
    auto y = torch::empty_like(x);
    double *a = x.data_ptr<double>(), *b = y.data_ptr<double>();
    at::parallel_for(0, x.numel(), 1024, [&](int64_t lo, int64_t hi) {
        for (int64_t i = lo; i < hi; ++i) b[i] = 2 * a[i];
    });
    return y;
}
"""


def cpp_extension_build() -> tuple[float | None, str]:
    try:
        import ninja  # noqa: F401
        from torch.utils import cpp_extension
    except ImportError as err:
        return None, f"skipped ({err})"
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        try:
            cpp_extension.load_inline("tg_bench_ext", cpp_sources=[CPP_SRC],
                                      functions=["scale2"], build_directory=tmp,
                                      extra_cflags=["-O2"], verbose=False)
        except Exception as err:  # noqa: BLE001 - a missing compiler or headers
            return None, f"skipped ({type(err).__name__})"
        return time.perf_counter() - t0, "compiled at first use"


def solve_speed(batch: int, threads: int, repeats: int):
    import numba

    import _numba_gd as nb
    from bench_growth_distance import make_problem
    from torchgpe.contact.growth_distance import kernel_solve
    from torchgpe.contact._solver import kernel_params
    from torchgpe.contact.growth_distance import _prepare

    box, hexa, pose_i, pose_j = make_problem(batch, torch.float64, 20.0)
    pairs = _prepare(box, pose_i, hexa, pose_j, 50, None, None)
    dhat, Ri, Vi, p_i, Rj, Vj, p_j = (t.detach() for t in pairs.inputs)
    prm = np.array(kernel_params(torch.float64, 50, 1e-12), dtype=np.float64)
    x, sig = np.empty((batch, 3)), np.empty(batch)
    it, st = np.empty(batch, np.int64), np.empty(batch, np.int64)
    args = (dhat.numpy(), Ri.numpy(), Vi.numpy().copy(), float(p_i[0]), Rj.numpy(),
            Vj.numpy().copy(), float(p_j[0]), prm, x, sig, it, st)
    numba.set_num_threads(threads)
    torch.set_num_threads(threads)
    t_nb = best_of(lambda: nb.solve_batch(*args), repeats) / batch
    holder = {}

    def c_call():
        holder["sol"] = kernel_solve(*pairs.inputs, None, max_iterations=50, tol=1e-12,
                                     terms=False)[0]

    t_c = best_of(c_call, repeats) / batch
    sol = holder["sol"]
    agree = float(np.abs(sig - sol.sig.numpy()).max())
    return t_c, t_nb, agree, float((st == 0).mean()), float(sol.converged.double().mean())


def custom_op_overhead(repeats: int):
    """Seconds per one-pair call: the ctypes path, and the same kernel call as a
    torch.library custom op (schema parsing, the dispatcher, fake-tensor registration)."""
    from bench_growth_distance import make_problem

    box, hexa, pose_i, pose_j = make_problem(1, torch.float64, 20.0)

    @torch.library.custom_op("torchgpe_bench::gd_sigma", mutates_args=())
    def gd_sigma(pi: torch.Tensor, pj: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return tg.growth_distance(box, pi, hexa, pj).sigma.clone()

    @gd_sigma.register_fake
    def _(pi, pj):
        return pi.new_empty(pi.shape[:-1])

    def direct():
        with torch.no_grad():
            return tg.growth_distance(box, pose_i, hexa, pose_j).sigma

    def via_op():
        return gd_sigma(pose_i, pose_j)

    n = 2000
    t_direct = best_of(lambda: [direct() for _ in range(n)], repeats) / n
    t_op = best_of(lambda: [via_op() for _ in range(n)], repeats) / n
    return t_direct, t_op


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--quick", action="store_true", help="small batch, no cpp_extension")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    assert _kernels.available(), _kernels.unavailable_reason()
    batch, repeats = (1024, 2) if args.quick else (args.batch, 5)
    rows = []
    t_build = c_build_seconds()
    t_load = c_first_call()
    with tempfile.TemporaryDirectory() as cache:
        imp_cold, first_cold = numba_first_call(cache)
        imp_warm, first_warm = numba_first_call(cache)
    cpp_s, cpp_note = (None, "skipped (--quick)") if args.quick else cpp_extension_build()
    speeds = {th: solve_speed(batch, th, repeats) for th in (1, 2)}
    t_direct, t_op = custom_op_overhead(3)
    for th, (t_c, t_nb, agree, conv_nb, conv_c) in speeds.items():
        print(f"{th} thread(s), batch {batch}: C {t_c * 1e6:.2f} us/pair, numba "
              f"{t_nb * 1e6:.2f} us/pair ({t_nb / t_c:.2f}x C); max |sigma diff| {agree:.1e}; "
              f"converged C {conv_c:.4f} numba {conv_nb:.4f}")
    print(f"C: install-time build {t_build:.2f} s (gcc), library load in a fresh process "
          f"{t_load * 1e3:.2f} ms")
    print(f"numba: cold first call {imp_cold + first_cold:.2f} s (import {imp_cold:.2f} + JIT "
          f"{first_cold:.2f}), cached {imp_warm + first_warm:.2f} s")
    print(f"cpp_extension.load_inline, one trivial op: "
          f"{'%.1f s' % cpp_s if cpp_s is not None else '-'} ({cpp_note})")
    print(f"one pair, one call: ctypes {t_direct * 1e6:.1f} us, as a torch.library custom op "
          f"{t_op * 1e6:.1f} us ({t_op / t_direct:.2f}x)")
    c1, c2 = speeds[1][0], speeds[2][0]
    n1, n2 = speeds[1][1], speeds[2][1]
    rows = [
        dict(mechanism="C at install time + ctypes (shipped)",
             needs="a C compiler at install (gcc/clang); none at run time",
             first_call_s=t_load, build_s=t_build, us_per_pair_1t=c1 * 1e6,
             us_per_pair_2t=c2 * 1e6, vs_c_1t=1.0, one_pair_call_us=t_direct * 1e6),
        dict(mechanism="numba njit(cache=True) + prange",
             needs="numba + llvmlite (208 MB installed here); no compiler",
             first_call_s=imp_cold + first_cold, build_s=0.0, us_per_pair_1t=n1 * 1e6,
             us_per_pair_2t=n2 * 1e6, vs_c_1t=n1 / c1, one_pair_call_us=float("nan")),
        dict(mechanism="torch.library.custom_op around the C call",
             needs="as C; registration at import",
             first_call_s=t_load, build_s=t_build, us_per_pair_1t=c1 * 1e6,
             us_per_pair_2t=c2 * 1e6, vs_c_1t=1.0, one_pair_call_us=t_op * 1e6),
        dict(mechanism="torch.utils.cpp_extension (JIT, at::parallel_for)",
             needs="a C++ compiler, ninja and the torch headers at first use",
             first_call_s=cpp_s if cpp_s is not None else float("nan"),
             build_s=cpp_s if cpp_s is not None else float("nan"),
             us_per_pair_1t=float("nan"), us_per_pair_2t=float("nan"), vs_c_1t=float("nan"),
             one_pair_call_us=float("nan")),
    ]
    write_results(
        args.out, "bench_kernel_mechanisms" + ("_quick" if args.quick else ""), rows,
        [("mechanism", "mechanism", "s"), ("a user needs", "needs", "s"),
         ("build s", "build_s", ".2f"), ("first call s", "first_call_s", ".4f"),
         ("us/pair, 1 thread", "us_per_pair_1t", ".2f"),
         ("us/pair, 2 threads", "us_per_pair_2t", ".2f"), ("/ C, 1 thread", "vs_c_1t", ".2f"),
         ("one pair, one call us", "one_pair_call_us", ".1f")],
        preamble=f"Kernel mechanisms on torchgpe's growth-distance solve (direct, box vs "
                 f"hexagonal prism, p = 20, batch {batch}, float64); numba's port agrees with "
                 f"the C kernel to {speeds[1][2]:.1e} in sigma. numba's first call: cold JIT "
                 f"in a fresh process (import {imp_cold:.2f} s + compile {first_cold:.2f} s), "
                 f"cached: {imp_warm + first_warm:.2f} s. cpp_extension: {cpp_note}; its "
                 "kernel speed would be the C kernel's (the same code), not measured. "
                 f"Python {sysconfig.get_python_version()}, torch {torch.__version__}.")


if __name__ == "__main__":
    main()
