"""Build of torchgpe's compiled CPU kernels, at install time (``pip install .`` / ``-e .``).

One shared library, ``torchgpe/_ckernels*.so``, holds both solvers' kernels: the
growth distance (``contact/_gd_kernel.c``) and the contact-force SOCP
(``forces/_socp_kernel.c``). They are plain C99 with POSIX threads, no Python headers, and
are called through ctypes by ``torchgpe/_kernels.py``. The build is optional: where no C
compiler works, the install still succeeds and torchgpe runs its pure-PyTorch paths (and
says so with a warning). The library embeds a digest of its sources, so that a stale build
(sources changed, not rebuilt) is detected at load and not used.
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup

SOURCES = ["torchgpe/contact/_gd_kernel.c", "torchgpe/forces/_socp_kernel.c"]
HEADERS = ["torchgpe/contact/_gd_kernel_impl.h"]


def source_digest() -> str:
    # the same digest as torchgpe._kernels.source_digest()
    h = hashlib.sha256()
    for name in SOURCES + HEADERS:
        h.update(Path(name).read_bytes())
    return h.hexdigest()[:16]


setup(ext_modules=[Extension(
    "torchgpe._ckernels", sources=SOURCES, depends=HEADERS, optional=True,
    define_macros=[("TG_SOURCE_DIGEST", f'"{source_digest()}"')],
    extra_compile_args=["-O3", "-std=c99", "-fno-math-errno"],
    libraries=["m", "pthread"])])
