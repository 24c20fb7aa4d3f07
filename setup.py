"""Build of torchgpe's compiled CPU kernels, at install time (``pip install .`` / ``-e .``).

One shared library, ``torchgpe/_ckernels*.so``, holds both solvers' kernels: the
growth distance (``contact/_gd_kernel.c``) and the contact-force SOCP
(``forces/_socp_kernel.c``). They are plain C99 with POSIX threads, no Python headers, and
are called through ctypes by ``torchgpe/_kernels.py``. The build is optional: where no C
compiler works, the install still succeeds and torchgpe runs its pure-PyTorch paths (and
says so with a warning). The library embeds a digest of its sources, so that a stale build
(sources changed, not rebuilt) is detected at load and not used.
"""

import importlib.util

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# the loader itself (standard library only) names the sources and computes their digest,
# so the build and the load-time check cannot disagree
_spec = importlib.util.spec_from_file_location("_tg_kernels", "torchgpe/_kernels.py")
kernels = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kernels)
SOURCES = [f"torchgpe/{name}" for name in kernels.SOURCES if name.endswith(".c")]
HEADERS = [f"torchgpe/{name}" for name in kernels.SOURCES if name.endswith(".h")]


class BuildWithOpenMP(build_ext):
    """With OpenMP where the compiler has it: the growth-distance kernel's threads are then
    the process's OpenMP threads (PyTorch's libgomp, already loaded), which would otherwise
    spin beside them after every PyTorch operation. Without it, POSIX threads."""

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception:  # no OpenMP here: build again without it
            ext.extra_compile_args = [a for a in ext.extra_compile_args if a != "-fopenmp"]
            ext.extra_link_args = [a for a in ext.extra_link_args if a != "-fopenmp"]
            super().build_extension(ext)


setup(cmdclass={"build_ext": BuildWithOpenMP}, ext_modules=[Extension(
    "torchgpe._ckernels", sources=SOURCES, depends=HEADERS, optional=True,
    define_macros=[("TG_SOURCE_DIGEST", f'"{kernels.source_digest()}"')],
    extra_compile_args=["-O3", "-std=c99", "-fno-math-errno", "-ffp-contract=off", "-fopenmp"],
    extra_link_args=["-fopenmp"], libraries=["m", "pthread"])])
