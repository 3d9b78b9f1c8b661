"""Malformed and hostile HDF5 files: every reader checks a dataset's metadata before reading its data."""

from __future__ import annotations

import shutil
import tracemalloc

import h5py
import numpy as np
import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.recording import read_estimate, read_recording, write_estimate, write_recording
from fgtrack.types import Estimate
from test_recording import synthetic_recording


@pytest.fixture(scope="module")
def valid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("bounded") / "ok.h5"
    write_recording(path, synthetic_recording())
    return path


def _variant(valid_file, tmp_path, edit):
    path = tmp_path / "bad.h5"
    shutil.copy(valid_file, path)
    with h5py.File(path, "a") as f:
        edit(f)
    return path


def _replace(f, name, **kwargs):
    if name in f:
        del f[name]
    return f.create_dataset(name, **kwargs)


def _unwritten_time(f):
    d = _replace(f, "time", shape=(4_000_000_000,), dtype="f8", chunks=(4096,))
    d[:200] = 0.01 * np.arange(200)


def _unwritten_gyr(f):
    n = f["time"].shape[0]
    d = _replace(f, "base/gyr", shape=(n, 3), dtype="f8", chunks=(16, 3))
    d[:16] = 0.0


def _unallocated_contiguous(f):
    _replace(f, "target/acc", shape=(f["time"].shape[0], 3), dtype="f8")  # never written: no storage


def _too_compressed(f):
    n = 1_000_000  # 8 MB of zeros stored in a few kB
    _replace(f, "reference/zeros", data=np.zeros(n), chunks=(n // 4,), compression="gzip", compression_opts=9)


def _external(f):
    _replace(f, "reference/outside", shape=(1000,), dtype="f8", external=[("/dev/zero", 0, h5py.h5f.UNLIMITED)])


def _virtual(f):
    layout = h5py.VirtualLayout(shape=(10_000_000_000,), dtype="f8")
    del f["time"]
    f.create_virtual_dataset("time", layout, fillvalue=0.0)


HOSTILE = {
    "unwritten /time chunks": (_unwritten_time, "/time: declares shape (4000000000,)"),
    "unwritten /base/gyr chunks": (_unwritten_gyr, "/base/gyr: declares shape"),
    "unallocated contiguous": (_unallocated_contiguous, "/target/acc: declares shape"),
    "external storage": (_external, "/reference/outside: declares shape (1000,) (8000 bytes) stored outside"),
    "virtual dataset": (_virtual, "/time: declares shape (10000000000,)"),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_recording_refused_in_bounded_memory(valid_file, tmp_path, name):
    edit, message = HOSTILE[name]
    path = _variant(valid_file, tmp_path, edit)
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            read_recording(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(info.value).startswith(message), str(info.value)
    assert str(path) in str(info.value)
    assert peak < 20 * 2**20, f"{peak / 2**20:.1f} MiB allocated to refuse the file"


def test_info_refuses_unwritten_chunks_with_one_line(valid_file, tmp_path, capsys):
    path = _variant(valid_file, tmp_path, _unwritten_time)
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stores only 1 of its 976563 chunks" in err[0], err


def test_chunked_and_compressed_valid_file_still_reads(valid_file, tmp_path):
    """A file written chunked with gzip (as other tools do) passes the storage check."""
    rec = read_recording(valid_file)
    path = tmp_path / "gzip.h5"
    with h5py.File(valid_file, "r") as src, h5py.File(path, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v

        def copy(name, obj):
            if isinstance(obj, h5py.Dataset):
                kw = dict(chunks=True, compression="gzip") if obj.ndim else {}
                d = dst.create_dataset(name, data=obj[()], **kw)
                for k, v in obj.attrs.items():
                    d.attrs[k] = v

        src.visititems(copy)
    again = read_recording(path)
    np.testing.assert_array_equal(again.base_gyr, rec.base_gyr)


def test_dataset_compressed_beyond_the_bound_refused(valid_file, tmp_path, monkeypatch):
    """A dataset stored more than MAX_COMPRESSION_RATIO times smaller than it declares is refused, naming it.

    Deflate stays below the bound (1032:1 at most), so the bound is lowered here to reach it.
    """
    import fgtrack.recording as recording

    path = _variant(valid_file, tmp_path, _too_compressed)
    read_recording(path)  # a constant array gzip shrinks about a thousand times: accepted
    monkeypatch.setattr(recording, "MAX_COMPRESSION_RATIO", 100)
    with pytest.raises(InputError, match=r"^/reference/zeros: declares shape \(1000000,\) \(8000000 bytes\) but the "
                                         r"file stores only \d+ bytes for it"):
        read_recording(path)


def _estimate(n):
    t = 0.01 * np.arange(n)
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    return Estimate(time=t, p_tb=np.zeros((n, 3)), v_tb=np.zeros((n, 3)), q_bt=q, q_gb=q, method="ekf",
                    earth_field=np.array([1.0, 0, 0]))


def test_hostile_estimate_refused(tmp_path):
    path = tmp_path / "est.h5"
    write_estimate(path, _estimate(100))
    with h5py.File(path, "a") as f:
        del f["p_tb"]
        d = f.create_dataset("p_tb", shape=(100, 3), dtype="f8", chunks=(10, 3))
        d[:10] = 0.0
    with pytest.raises(InputError, match=r"^/p_tb: declares shape \(100, 3\) \(2400 bytes\) but the file stores "
                                         r"only 1 of its 10 chunks"):
        read_estimate(path)


def test_hostile_estimate_extra_refused_before_reading(tmp_path):
    path = tmp_path / "est.h5"
    write_estimate(path, _estimate(100))
    with h5py.File(path, "a") as f:
        f.create_dataset("diagnostics/big", shape=(10**10,), dtype="f8", chunks=(10**6,))
    with pytest.raises(InputError, match=r"^/diagnostics/big: declares shape"):
        read_estimate(path)


def test_hostile_broad_trial_refused_before_reading(tmp_path):
    """A BROAD trial whose array declares 10^10 rows in unwritten chunks: one message, no allocation."""
    from test_broad import simulated_trial, write_hdf5

    from fgtrack.broad import read_broad

    fields, attrs, _ = simulated_trial()
    path = tmp_path / "trial.hdf5"
    write_hdf5(path, fields, attrs)
    with h5py.File(path, "a") as f:
        name = next(iter(f))
        del f[name]
        f.create_dataset(name, shape=(10**10, 3), dtype="f8", chunks=(4096, 3))
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match=rf"^/{name}: declares shape \(10000000000, 3\)"):
            read_broad(path)
        assert tracemalloc.get_traced_memory()[1] < 20 * 2**20
    finally:
        tracemalloc.stop()
