"""Helpers and fixtures shared by the tests.

- numerical derivatives on the manifold (right perturbation, as every model Jacobian);
- where the shared BROAD trials are, and a marker that skips a test, saying why, without them.

The test modules import the helpers by name (``from conftest import numeric_jacobian``):
pytest puts this folder on ``sys.path``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from fgtrack.rotations import exp_so3, quat_to_rot

#: Step of the central differences.
EPS = 1e-6


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """A uniformly random rotation matrix, (3, 3), or (n, 3, 3)."""
    q = rng.normal(size=(4,) if n is None else (n, 4))
    return quat_to_rot(q / np.linalg.norm(q, axis=-1, keepdims=True))


def rot_right(R: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The right perturbation ``R Exp(d)`` (the convention of every model Jacobian)."""
    return R @ exp_so3(d)


def numeric_jacobian(f, x, retract=lambda x, d: x + d, dim: int | None = None, eps: float = EPS) -> np.ndarray:
    """Central differences of ``f`` at ``x`` along the tangent directions of ``retract``, (..., dim)."""
    dim = dim or np.size(x)
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        cols.append((f(retract(x, d)) - f(retract(x, -d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def broad_dir() -> Path | None:
    """The shared BROAD trials: ``$FGTRACK_BROAD_DIR``, else ``shared/data/broad`` beside the repository."""
    if os.environ.get("FGTRACK_BROAD_DIR"):
        return Path(os.environ["FGTRACK_BROAD_DIR"])
    here = Path(__file__).resolve().parents[1]
    for parent in [here.parent, *here.parent.parents]:
        if (parent / "shared/data/broad").is_dir():
            return parent / "shared/data/broad"
    return None


def broad_trial(name: str) -> Path | None:
    """The path of a shared BROAD trial (``"02_undisturbed_slow_rotation_B.hdf5"``), None where it is absent."""
    d = broad_dir()
    path = None if d is None else d / name
    return path if path is not None and path.exists() else None


#: Skips a test that needs the shared BROAD trials where they are absent.
needs_broad = pytest.mark.skipif(broad_trial("02_undisturbed_slow_rotation_B.hdf5") is None,
                                 reason="the shared BROAD trials (../shared/data/broad or $FGTRACK_BROAD_DIR) "
                                        "are absent")
