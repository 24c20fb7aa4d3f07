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
tensors and the reference the tests compare the kernels with. The interface (status codes,
shared constants, structures, every exported prototype) is declared once, in
``_ckernels.h``; this module builds its ctypes structures (``STRUCTS``), signatures and
``CONSTANTS`` from that header, and the C sources include it. A missing or refused library
gives one ``RuntimeWarning`` that says why. ``calls`` counts kernel launches by name, so
that tests can tell that a call really went through the kernel.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import os
import re
import stat
import warnings
from collections import Counter
from pathlib import Path

__all__ = ["available", "library", "calls", "source_digest", "unavailable_reason", "CONSTANTS",
           "STRUCTS"]

_HERE = Path(__file__).parent
#: the kernel sources (relative to the package), in digest order; setup.py builds these
SOURCES = ("contact/_gd_kernel.c", "forces/_socp_kernel.c", "estimation/_model_kernel.c",
           "contact/_gd_kernel_impl.h", "contact/_gd_dogleg.h", "contact/_gd_lanes.h",
           "_ckernels.h")
_lib: ctypes.CDLL | None = None
_reason: str | None = None  # why the library is not used (None: not tried yet / loaded)
_tried = False
calls: Counter = Counter()

_i64, _f64, _ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
#: the one declaration of the compiled interface: constants, structures and prototypes
HEADER = _HERE / "_ckernels.h"
_C_TYPES = {"int64_t": _i64, "double": _f64}


def _parse_header(text: str):
    """``(constants, structures, signatures)`` from ``_ckernels.h``: ``#define TG_NAME
    number`` lines, ``typedef struct {...} tg_name_t;`` blocks (ctypes Structures with the
    same fields) and the prototypes of the exported functions."""
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    constants = {name: (int(v) if re.fullmatch(r"[+-]?\d+", v) else float(v))
                 for name, v in re.findall(r"#define\s+(TG_\w+)\s+\(?([-+0-9.eE]+)\)?", text)}
    structs: dict[str, type] = {}
    for body, name in re.findall(r"typedef struct\s*\{(.*?)\}\s*(\w+)\s*;", text, flags=re.S):
        fields = []
        for decl in filter(None, (d.strip() for d in body.split(";"))):
            base = re.match(r"(?:const\s+)?(\w+)", decl).group(1)
            for item in decl[decl.index(base) + len(base):].split(","):
                item = item.strip()
                fields.append((item.lstrip("*").strip(), _ptr if item.startswith("*")
                               else _C_TYPES[base]))
        structs[name] = type(name, (ctypes.Structure,), {"_fields_": fields})

    def ctype(decl: str):
        decl = decl.strip()
        base = re.match(r"(?:const\s+)?(\w+)", decl).group(1)
        if "*" not in decl:
            return _C_TYPES[base]
        if base in structs:
            return ctypes.POINTER(structs[base])
        return ctypes.c_char_p if base == "char" else _ptr

    signatures = {}
    for ret, name, args in re.findall(r"^([\w ]+?\*?)\s*(tg_\w+)\(([^)]*)\);", text,
                                      flags=re.M):
        argtypes = [] if args.strip() in ("", "void") else [ctype(a) for a in args.split(",")]
        signatures[name] = (ctype(ret), argtypes)
    return constants, structs, signatures


CONSTANTS, STRUCTS, _HEADER_SIGNATURES = _parse_header(HEADER.read_text())
# Signatures of every exported kernel: (restype, argtypes); a pointer is a tensor's
# data_ptr(), and shapes and dtypes are checked by the Python wrappers that call them.
_SIGNATURES = dict(_HEADER_SIGNATURES)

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
