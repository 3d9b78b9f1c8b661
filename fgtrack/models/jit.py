"""Compiling the single-sample model kernels, and the 3 x 3 helpers they share.

The EKF runs every model once per sample on 3-vectors and 3 x 3 matrices,
where interpreted Python or numpy spends its time on call overhead, not on
arithmetic. The models' single-sample forms are therefore written as plain
loops over floats and compiled with numba:

- numba is well kept (NumFOCUS, releases following numpy's), installs as a
  wheel from PyPI and needs no compiler or build step;
- it compiles ordinary numeric Python and numpy code, so each kernel stays
  readable beside the model's equations and is tested like any function;
- ``cache=True`` keeps the machine code on disk beside the source, so a new
  process loads it in milliseconds instead of compiling it again.

Nothing is compiled at import: a kernel compiles, or loads from the cache, at
its first call. numba on its own checks a cached function against its own
source file only, not against the kernels it calls, so an edited kernel would
leave its callers' cached code stale. :class:`PackageCacheLocator` therefore
stamps every cached function of fgtrack with a digest of all of fgtrack's
compiled sources: any change to any of them recompiles them all (once, about a
minute). Importing this module registers that locator with numba; it applies to
fgtrack's files only. ``error_model="numpy"`` gives IEEE results (inf, NaN) for a
division by zero instead of an exception, as numpy does.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os

import numba
import numpy as np
from numba.core import caching

#: The fgtrack package folder: the files whose cached code :class:`PackageCacheLocator` stamps.
_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@functools.lru_cache(maxsize=1)
def compiled_sources_digest() -> str:
    """SHA-256 of every fgtrack source file that holds compiled code (those that use numba)."""
    h = hashlib.sha256()
    for root, dirs, files in os.walk(_PACKAGE_DIR):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            with open(os.path.join(root, name), "rb") as fh:
                text = fh.read()
            if b"njit" in text or b"numba" in text:
                h.update(os.path.relpath(os.path.join(root, name), _PACKAGE_DIR).encode() + b"\0" + text)
    return h.hexdigest()


# numba's cache classes (some were renamed without the underscore in newer releases)
_LocatorMixin = getattr(caching, "_SourceFileBackedLocatorMixin", None) or caching.SourceFileBackedLocatorMixin
_LocatorBase = getattr(caching, "_CacheLocator", None) or caching.CacheLocator


class PackageCacheLocator(_LocatorMixin, _LocatorBase):
    """numba's in-tree cache (``__pycache__`` beside the source) for fgtrack's functions, stamped with
    :func:`compiled_sources_digest` instead of the function's own file alone."""

    def __init__(self, py_func, py_file):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._cache_path = os.path.join(os.path.dirname(os.path.abspath(py_file)), "__pycache__")

    def get_cache_path(self):
        return self._cache_path

    def get_source_stamp(self):
        return compiled_sources_digest()

    @classmethod
    def from_function(cls, py_func, py_file):
        if not os.path.abspath(py_file).startswith(_PACKAGE_DIR + os.sep):
            return None
        return super().from_function(py_func, py_file)


def _register_locator() -> None:
    # numba consults these classes in order when it sets up a function's cache; fgtrack's comes first.
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    classes = getattr(impl, "_locator_classes", None)
    if classes is not None and PackageCacheLocator not in classes:
        classes.insert(0, PackageCacheLocator)


_register_locator()

__all__ = ["PackageCacheLocator", "compiled_sources_digest", "njit", "njit_reassoc", "mat3_mul", "mat3_tmul", "mat3_vec", "mat3_tvec", "skew_into", "rodrigues",
           "exp_so3_into", "rotate_right"]


def njit(func):
    """``numba.njit`` with the project's settings (on-disk cache, IEEE division)."""
    return numba.njit(cache=True, error_model="numpy")(func)


def njit_reassoc(func):
    """:func:`njit` allowing floating-point reassociation and fused multiply-add, so that loops of
    sums vectorise (results then differ from the sequential order in the last bits; NaN and inf
    are still handled as IEEE says)."""
    return numba.njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})(func)


@njit
def mat3_mul(A, B, out):
    """``out = A @ B`` for (3, 3) arrays (``out`` must not alias A or B)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit
def mat3_tmul(A, B, out):
    """``out = A^T @ B`` for (3, 3) arrays."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit
def mat3_vec(A, x, out):
    """``out = A @ x`` for a (3, 3) and a (3,) array."""
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit
def mat3_tvec(A, x, out):
    """``out = A^T @ x`` for a (3, 3) and a (3,) array."""
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]


@njit
def skew_into(x, y, z, out):
    """``out = [v]x`` of ``v = (x, y, z)`` (see :func:`fgtrack.rotations.skew`)."""
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -z, y
    out[1, 0], out[1, 1], out[1, 2] = z, 0.0, -x
    out[2, 0], out[2, 1], out[2, 2] = -y, x, 0.0


@njit
def rodrigues(x, y, z):
    """The entries of ``Exp((x, y, z))`` [rad], Rodrigues' formula, as a row-major 9-tuple of floats.

    The one implementation of the exponential map on single vectors: compiled
    for the kernels (:func:`exp_so3_into`), and as plain Python
    (``rodrigues.py_func``) behind :func:`fgtrack.rotations.exp_so3_list`.
    """
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # I + a K + b K^2 with K^2 = phi phi^T - |phi|^2 I
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return (1.0 + b * (x * x - th2), bxy - a * z, bxz + a * y,
            bxy + a * z, 1.0 + b * (y * y - th2), byz - a * x,
            bxz - a * y, byz + a * x, 1.0 + b * (z * z - th2))


@njit
def exp_so3_into(x, y, z, out):
    """``out = Exp((x, y, z))`` (see :func:`fgtrack.rotations.exp_so3`)."""
    e = rodrigues(x, y, z)
    out[0, 0], out[0, 1], out[0, 2] = e[0], e[1], e[2]
    out[1, 0], out[1, 1], out[1, 2] = e[3], e[4], e[5]
    out[2, 0], out[2, 1], out[2, 2] = e[6], e[7], e[8]


@njit
def right_jacobian_into(x, y, z, out):
    """``out = J_r((x, y, z))``, the right Jacobian of SO(3): ``Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)``.

    The one implementation (see :func:`fgtrack.rotations.right_jacobian`); ``out`` is (3, 3).
    """
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
        b = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
    else:
        th = math.sqrt(th2)
        a = (1.0 - math.cos(th)) / th2
        b = (th - math.sin(th)) / (th2 * th)
    # I - a K + b K^2 with K^2 = phi phi^T - |phi|^2 I
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    out[0, 0], out[0, 1], out[0, 2] = 1.0 + b * (x * x - th2), bxy + a * z, bxz - a * y
    out[1, 0], out[1, 1], out[1, 2] = bxy - a * z, 1.0 + b * (y * y - th2), byz + a * x
    out[2, 0], out[2, 1], out[2, 2] = bxz + a * y, byz - a * x, 1.0 + b * (z * z - th2)


@njit
def rotate_right(R, x, y, z, out):
    """``out = R @ Exp((x, y, z))`` (the right retraction on SO(3)); ``out`` may be R itself."""
    E = np.empty((3, 3))
    exp_so3_into(x, y, z, E)
    T = np.empty((3, 3))
    mat3_mul(R, E, T)
    out[:, :] = T
