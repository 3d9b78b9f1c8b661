"""Likely unit mistakes are named, and a plausible recording passes."""

import numpy as np
import pytest

from fgtrack.errors import InputError
from fgtrack.plausibility import check_units, unit_problems
from fgtrack.recording import read_recording, write_recording
from test_recording import synthetic_recording


@pytest.fixture
def rec():
    r = synthetic_recording()
    rng = np.random.default_rng(0)
    r.base_gyr = rng.normal(size=r.base_gyr.shape) * 0.5
    r.target_gyr = rng.normal(size=r.target_gyr.shape) * 1.0
    return r


def test_plausible_recording_passes(rec):
    assert unit_problems(rec) == []


@pytest.mark.parametrize("mistake, path, words", [
    ("gyr_deg", "/target/gyr", "deg/s"),
    ("acc_g", "/base/acc", "in g"),
    ("mag_uT_as_normalized", "/mag", "uT labelled 'normalized'"),
    ("mag_normalized_as_uT", "/mag", "labelled 'uT'"),
])
def test_unit_mistakes_are_named(rec, mistake, path, words, tmp_path):
    if mistake == "gyr_deg":
        rec.target_gyr = np.rad2deg(rec.target_gyr)
    elif mistake == "acc_g":
        rec.base_acc = rec.base_acc / 9.81
    elif mistake == "mag_uT_as_normalized":
        if rec.setup.mag_unit == "normalized":
            rec.mag = rec.mag * rec.setup.earth_field_uT
        else:
            rec.setup.mag_unit = "normalized"
    else:
        if rec.setup.mag_unit == "normalized":
            rec.setup.mag_unit = "uT"
        else:
            rec.mag = rec.mag / rec.setup.earth_field_uT
    with pytest.raises(InputError, match=path) as err:
        check_units(rec)
    assert words in str(err.value)
    write_recording(tmp_path / "bad.h5", rec)
    with pytest.raises(InputError, match=path):
        read_recording(tmp_path / "bad.h5")
    read_recording(tmp_path / "bad.h5", check_units=False)
