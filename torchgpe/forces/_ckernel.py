"""The compiled CPU kernel of the native force solver (``_socp_kernel.c``), built on first use.

The kernel is plain C (no Python or PyTorch headers), compiled once per source version
with the system C compiler (``$CC``, else ``cc``) into a cache folder
(``$TORCHGPE_CACHE``, else ``~/.cache/torchgpe``), and called through :mod:`ctypes` on
the tensors' memory. Where no compiler works, or with ``TORCHGPE_NO_CKERNEL=1``, the
native backend uses its pure-PyTorch solver instead (also the path for non-CPU tensors).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

from ._pdip import TOLERANCES

__all__ = ["kernel_available", "socp_sensitivity", "socp_solve"]

_SOURCE = Path(__file__).with_name("_socp_kernel.c")
_FLAGS = ["-O3", "-shared", "-fPIC", "-std=c99"]
_lib = None
_failed = False
_TOLS = (ctypes.c_double * len(TOLERANCES))(*TOLERANCES)  # the stopping rules, one source


def _cache_dir() -> Path:
    root = os.environ.get("TORCHGPE_CACHE") or os.path.join(Path.home(), ".cache", "torchgpe")
    return Path(root) / "kernels"


def compiler() -> str | None:
    """The C compiler the kernel is built with: ``$CC``, else ``cc`` or ``gcc`` on PATH."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _build() -> ctypes.CDLL | None:
    src = _SOURCE.read_bytes()
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    key = hashlib.sha256(src + " ".join([cc] + _FLAGS).encode()).hexdigest()[:16]
    name = f"socp_kernel_{key}.so"
    for folder in (_cache_dir(), Path(tempfile.gettempdir()) / "torchgpe-kernels"):
        out = folder / name
        if out.exists():
            break
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:  # atomic: build, then rename
                tmp_so = Path(tmp) / name
                subprocess.run([cc, *_FLAGS, str(_SOURCE), "-o", str(tmp_so), "-lm"],
                               check=True, capture_output=True)
                os.replace(tmp_so, out)
            break
        except PermissionError:  # a read-only cache folder: try the temporary one
            continue
    lib = ctypes.CDLL(str(out))
    f = lib.tg_socp_solve
    f.restype = ctypes.c_int64
    f.argtypes = ([ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 3 + [ctypes.c_double]
                  + [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 6)
    h = lib.tg_socp_sensitivity
    h.restype = ctypes.c_int64
    h.argtypes = [ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 6
    return lib


def kernel_available() -> bool:
    """Whether the compiled CPU kernel is in use (building it on the first call)."""
    global _lib, _failed
    if _lib is not None:
        return True
    if _failed or os.environ.get("TORCHGPE_NO_CKERNEL", "") not in ("", "0"):
        return False
    try:
        _lib = _build()
    except (OSError, RuntimeError, subprocess.CalledProcessError) as err:
        _failed = True
        detail = getattr(err, "stderr", b"") or b""
        warnings.warn(f"torchgpe: the native force solver's C kernel could not be built "
                      f"({err} {detail.decode(errors='replace')[:500]}); using the "
                      "pure-PyTorch solver", RuntimeWarning, stacklevel=2)
        return False
    return True


def socp_solve(Q, c, tau, tau_rel: float = 0.0, initial=None, *, max_iter: int,
               warm_budget: int):
    """Central point of the barrier problem (see ``_socp_kernel.c``).

    Q (B, 3m, 3m), c (B, 3m), tau (B,) absolute barrier weights, initial (B, 3m) or None:
    float64 CPU tensors; ``tau_rel`` a barrier weight relative to each problem's scale,
    added to ``tau``. Returns g, z (B, 3m), the absolute barrier weights (B,), iterations
    (B,) int64 and status (B,) int64 (1 converged, 0 iteration cap, -1 numerical failure).
    """
    B, n = c.shape
    Q, c, tau = Q.contiguous(), c.contiguous(), tau.contiguous()
    if initial is not None:
        initial = initial.contiguous()
    g, z, tau_out = torch.empty_like(c), torch.empty_like(c), torch.empty_like(tau)
    iters = torch.empty(B, dtype=torch.int64)
    status = torch.empty(B, dtype=torch.int64)
    rc = _lib.tg_socp_solve(B, n // 3, Q.data_ptr(), c.data_ptr(), tau.data_ptr(),
                            float(tau_rel), None if initial is None else initial.data_ptr(),
                            int(max_iter), int(warm_budget), _TOLS, g.data_ptr(), z.data_ptr(),
                            tau_out.data_ptr(), iters.data_ptr(), status.data_ptr())
    if rc != 0:
        raise MemoryError("the native force solver's C kernel could not allocate its workspace")
    return g, z, tau_out, iters, status


def socp_sensitivity(Q, g, z, tau, rhs):
    """``u`` of :func:`torchgpe.forces._native.sensitivity_solve`, computed by the kernel.

    Q (B, 3m, 3m), g, z, rhs (B, 3m), tau (B,): float64 CPU tensors. Returns u (B, 3m).
    """
    B, n = g.shape
    Q, g, z, tau, rhs = (t.detach().contiguous() for t in (Q, g, z, tau, rhs))
    u = torch.empty_like(rhs)
    bad = _lib.tg_socp_sensitivity(B, n // 3, Q.data_ptr(), g.data_ptr(), z.data_ptr(),
                                   tau.data_ptr(), rhs.data_ptr(), u.data_ptr())
    if bad < 0:
        raise MemoryError("the native force solver's C kernel could not allocate its workspace")
    return u
