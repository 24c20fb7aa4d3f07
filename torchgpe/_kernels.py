"""The compiled CPU kernels: one library, built at install time, loaded through ctypes.

``setup.py`` compiles ``contact/_gd_kernel.c`` (growth distance) and
``forces/_socp_kernel.c`` (contact-force SOCP) into ``torchgpe/_ckernels*.so`` when the
package is installed. Nothing is compiled at run time. The library is loaded only if:

- it sits in the package folder, and neither the file nor that folder is writable by
  other users;
- it was built from the sources shipped beside it (its embedded digest matches, so a stale
  editable build is never used);
- ``TORCHGPE_NO_CKERNEL`` is unset or ``0``.

Otherwise every solver runs its pure-PyTorch path, which is also the path for non-CPU
tensors and the reference the tests compare the kernels with. A missing or refused library
gives one ``RuntimeWarning`` that says why. ``calls`` counts kernel launches by name, so
that tests can tell that a call really went through the kernel.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import os
import stat
import warnings
from collections import Counter
from pathlib import Path

__all__ = ["available", "library", "calls", "source_digest", "unavailable_reason"]

_HERE = Path(__file__).parent
#: the kernel sources (relative to the package), in digest order; setup.py builds these
SOURCES = ("contact/_gd_kernel.c", "forces/_socp_kernel.c", "estimation/_model_kernel.c",
           "contact/_gd_kernel_impl.h")
_lib: ctypes.CDLL | None = None
_reason: str | None = None  # why the library is not used (None: not tried yet / loaded)
_tried = False
calls: Counter = Counter()

_i64, _f64, _ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
# Signatures of every exported kernel: (restype, argtypes). A pointer is a tensor's
# data_ptr(); shapes and dtypes are checked by the Python wrappers that call them.
_SIGNATURES = {
    "tg_socp_solve": (_i64, [_i64, _i64] + [_ptr] * 3 + [_f64] + [_ptr, _i64, _i64]
                      + [_ptr] * 6),
    "tg_socp_sensitivity": (_i64, [_i64, _i64] + [_ptr] * 6),
    "tg_source_digest": (ctypes.c_char_p, []),
    # tg_wrist_model_linearize(E, T, k, nthreads, gd_params, X, dX, m_i, n_i, V_i, p_i, c_i,
    #   X_j, m_j, n_j, V_j, p_j, c_j, deg2, x0, S, gamma, W, D_inv, reg, smoothing, tau_rel,
    #   max_newton, warm_budget, socp_tols, f0, k1, k2, horizon, piece_j, residual, J,
    #   forces, pred, gaps, normals, gd_status, force_status)
    "tg_wrist_model_linearize": (_i64, [_i64] * 4 + [_ptr] * 3 + [_i64, _i64] + [_ptr] * 4
                                 + [_i64, _i64] + [_ptr] * 3 + [_f64] + [_ptr] * 5
                                 + [_f64] * 3 + [_i64, _i64, _ptr, _ptr, _f64, _f64, _f64]
                                 + [_ptr] * 9),
    # tg_planar_wrist_lm(P, S, T, nthreads, gd_params, m_i, n_i, V_i, p_i, c_i, X_j, m_j, n_j,
    #   V_j, p_j, c_j, deg2, nominal, axis, F, S, G, W, D_inv, reg, smoothing, tau_rel,
    #   max_newton, warm_budget, socp_tols, k1, k2, horizon, piece_j, max_iterations, tol,
    #   step_tol, damping,
    #   C, factors, max_step, lower, upper, drop_starts, lambda_max, prior_mean, prior_U,
    #   xi, res, cost, forces,
    #   pred, gaps, normals, conv, iters, done, J or NULL)
    "tg_planar_wrist_lm": (_i64, [_i64] * 4 + [_ptr] + [_i64] * 2 + [_ptr] * 4 + [_i64] * 2
                           + [_ptr] * 3 + [_f64, _ptr, _i64] + [_ptr] * 5 + [_f64] * 3
                           + [_i64] * 2 + [_ptr] + [_f64] * 3 + [_ptr, _i64] + [_f64] * 3
                           + [_i64]
                           + [_ptr] * 4 + [_i64, _f64] + [_ptr] * 13),
}
# tg_gd_solve_{f64,f32}(B, nthreads, params, dhat, R_i, V_i, n_i, V_i_stride, p_i,
#   p_i_stride, R_j, V_j, n_j, V_j_stride, p_j, p_j_stride, x0, x, sig, iters, res,
#   status, arm_i, arm_j, y, Ainv, xl_i, h_i, s_i, H_i, w_i, e_i, lu_i, xl_j, h_j, s_j,
#   H_j, w_j, e_j, lu_j)
_GD_ARGS = ([_i64, _i64, _ptr, _ptr, _ptr, _ptr, _i64, _i64, _ptr, _i64,
             _ptr, _ptr, _i64, _i64, _ptr, _i64] + [_ptr] * 24)
# tg_gd_posed_{f64,f32}(Bo, nthreads, params, X, k, dX, m_i, n_i, V_i, p_i, c_i, X_j, m_j,
#   n_j, V_j, p_j, c_j, deg2, x0, sigma, x, point, witness_i, witness_j, iters, res,
#   status, d_sigma, d_x, d_point)
_GD_POSED_ARGS = ([_i64, _i64, _ptr, _ptr, _i64, _ptr, _i64, _i64, _ptr, _ptr, _ptr, _ptr,
                   _i64, _i64, _ptr, _ptr, _ptr, _f64] + [_ptr] * 12)
# tg_gd_pairs_{f64,f32}(Bo, nthreads, params, X, X_stride, Xj, Xj_stride, m_i, n_i, V_i,
#   o_i, p_i, c_i, m_j, n_j, V_j, o_j, p_j, c_j, deg_rel, x0, sigma, x, point, witness_i,
#   witness_j, iters, res, status)
_GD_PAIRS_IN = ([_i64, _i64, _ptr, _ptr, _i64, _ptr, _i64, _i64, _i64] + [_ptr] * 4
                + [_i64, _i64] + [_ptr] * 4 + [_f64])
# tg_gd_pairs_vjp_{f64,f32}(<the inputs of tg_gd_pairs up to deg_rel>, sigma, x, status,
#   g_sigma, g_x, g_point, g_witness_i, g_witness_j, gX, gXj, gV_i, gp_i, gV_j, gp_j)
for _s in ("f64", "f32"):
    _SIGNATURES[f"tg_gd_solve_{_s}"] = (_i64, _GD_ARGS)
    _SIGNATURES[f"tg_gd_posed_{_s}"] = (_i64, _GD_POSED_ARGS)
    _SIGNATURES[f"tg_gd_pairs_{_s}"] = (_i64, _GD_PAIRS_IN + [_ptr] * 9)
    _SIGNATURES[f"tg_gd_pairs_vjp_{_s}"] = (_i64, _GD_PAIRS_IN + [_ptr] * 14)


def source_digest() -> str:
    """Digest of the kernel sources in this package (the one ``setup.py`` embeds)."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((_HERE / name).read_bytes())
    return h.hexdigest()[:16]


def _library_path() -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = _HERE / f"_ckernels{suffix}"
        if path.exists():
            return path
    return None


def _writable_by_others(path: Path) -> bool:
    return bool(path.stat().st_mode & stat.S_IWOTH)


def _load() -> tuple[ctypes.CDLL | None, str | None]:
    if os.environ.get("TORCHGPE_NO_CKERNEL", "") not in ("", "0"):
        return None, "disabled by TORCHGPE_NO_CKERNEL"
    path = _library_path()
    if path is None:
        return None, ("torchgpe was installed without its compiled kernels (no C compiler "
                      "at install time?); reinstall with a C compiler to get them")
    for p in (path, path.parent):
        if _writable_by_others(p):
            return None, f"{p} is writable by other users; refusing to load {path.name}"
    try:
        lib = ctypes.CDLL(str(path))
        for name, (restype, argtypes) in _SIGNATURES.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
    except (OSError, AttributeError) as err:
        return None, f"{path.name} could not be loaded ({err}); reinstall torchgpe"
    built = lib.tg_source_digest().decode()
    if built != source_digest():
        return None, (f"{path.name} was built from other sources (digest {built}, sources "
                      f"{source_digest()}); rebuild it with `pip install -e .`")
    return lib, None


def available() -> bool:
    """Whether the compiled kernels are in use (loading them on the first call)."""
    global _lib, _reason, _tried
    if not _tried:
        _tried = True
        _lib, _reason = _load()
        if _lib is None and not _reason.startswith("disabled"):
            warnings.warn(f"torchgpe: compiled kernels not used: {_reason}. The solvers run "
                          "their pure-PyTorch paths (much slower on CPU).", RuntimeWarning,
                          stacklevel=3)
    return _lib is not None


def unavailable_reason() -> str | None:
    """Why the kernels are not used, or None when they are."""
    available()
    return _reason


def library() -> ctypes.CDLL:
    """The loaded library (call :func:`available` first)."""
    if _lib is None:
        raise RuntimeError(f"torchgpe's compiled kernels are not available: {_reason}")
    return _lib
