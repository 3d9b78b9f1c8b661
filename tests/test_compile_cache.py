"""numba's on-disk cache of fgtrack's kernels: stale code never loads after a source change."""

import numpy as np

from fgtrack.ekf import loop
from fgtrack.models import jit, magnetic


def test_every_fgtrack_kernel_is_cached_under_the_package_stamp():
    for dispatcher in (magnetic.magnetometer_kernel, loop.run_until_event, jit.rodrigues):
        locator = dispatcher._cache._impl._locator
        assert isinstance(locator, jit.PackageCacheLocator)
        # the stamp numba stores with the cached code and compares on loading: all compiled sources
        assert locator.get_source_stamp() == jit.compiled_sources_digest()


def test_the_stamp_changes_with_any_compiled_source_and_only_those(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    kernel, caller, plain = pkg / "sub" / "kernel.py", pkg / "caller.py", pkg / "plain.py"
    kernel.write_text("from jit import njit\n@njit\ndef f(x):\n    return x + 1\n")
    caller.write_text("from jit import njit\n@njit\ndef g(x):\n    return f(x)\n")
    plain.write_text("def h(x):\n    return x\n")
    monkeypatch.setattr(jit, "_PACKAGE_DIR", str(pkg))

    def digest():
        jit.compiled_sources_digest.cache_clear()
        return jit.compiled_sources_digest()

    try:
        first = digest()
        plain.write_text("def h(x):\n    return 2 * x\n")
        assert digest() == first                       # no compiled code in it
        kernel.write_text("from jit import njit\n@njit\ndef f(x):\n    return x + 2\n")
        assert digest() != first                       # a callee changed: the caller's cached code is stale too
    finally:
        jit.compiled_sources_digest.cache_clear()


def test_a_kernel_runs_after_the_locator_is_in_place():
    R = np.array(jit.rodrigues(0.0, 0.0, np.pi / 2)).reshape(3, 3)
    assert np.allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
