"""The setup file (TOML -> /setup), /setup/sigma/mag_map and the estimators' map prior."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from factors.calibration import CalibrationLayout, map_prior_covariance, prior_factors
from fgtrack.cli import main
from fgtrack.ekf.layout import calibration_prior
from fgtrack.smoother.calibration import setup_sigmas
from fgtrack.errors import InputError
from fgtrack.simulation.setup import MU0
from fgtrack.recording import read_recording, write_recording
from fgtrack.types import mag_map_prior_sigma
from fgtrack.setup_file import magnet_moment_from_dimensions, read_setup_file
from fgtrack.simulation.setup import LabSetup
from test_recording import synthetic_recording

SETUP = """\
earth_field_uT = 49.0
mag_unit = "normalized"
mag_range_uT = 800.0

[[magnetometer]]
position = [0.0, 0.0, 0.0]

[[magnetometer]]
position = [-0.05, -0.1, 0.0]
orientation = [0.7071068, 0.0, 0.0, 0.7071068]

[magnet]
position = [0.035, 0.010, -0.004]
shape = "cylinder"
diameter = 0.014
height = 0.005
remanence = 1.32

[sigma]
magnet_moment = 0.05
mag_position = [0.0, 0.001]
"""


def write(tmp_path, text, name="setup.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_setup_file_values(tmp_path):
    s = read_setup_file(write(tmp_path, SETUP)).setup
    assert s.n_mag == 2 and s.mag_unit == "normalized"
    np.testing.assert_allclose(s.mag_orientation[1], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(s.mag_orientation, axis=1), 1.0, atol=1e-12)
    assert s.mag_range == pytest.approx(800.0 / 49.0)
    assert s.sigma == {"magnet_moment": 0.05, "mag_position": pytest.approx([0.0, 0.001])}


def test_cylinder_moment_is_polarization_times_volume_over_mu0():
    """magpylib's dipole moment of a uniformly magnetised cylinder: J V / mu0 along z."""
    lab = LabSetup()
    m = magnet_moment_from_dimensions("cylinder", {"diameter": lab.magnet_diameter, "height": lab.magnet_height},
                                      lab.magnet_polarization)
    np.testing.assert_allclose(m, lab.magnet_moment, rtol=1e-9)
    cube = magnet_moment_from_dimensions("cuboid", {"size": [0.01, 0.02, 0.005]}, 1.2)
    np.testing.assert_allclose(cube, [0, 0, 1.2 * 1e-6 / MU0], rtol=1e-9)
    sphere = magnet_moment_from_dimensions("sphere", {"diameter": 0.01}, 1.0)
    np.testing.assert_allclose(sphere, [0, 0, np.pi / 6 * 1e-6 / MU0], rtol=1e-9)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("diameter = 0.014", "diameter = -0.014"), "magnet.diameter: -0.014, expected a positive"),
    (lambda s: s.replace("remanence = 1.32", "remanence = 13.2"), "magnet.remanence: 13.2 T"),
    (lambda s: s.replace("height = 0.005", "height = 5"), "magnet.height: 5 m: lengths are in metres"),
    (lambda s: s.replace("height = 0.005\n", ""), "magnet.height: missing"),
    (lambda s: s.replace("shape = \"cylinder\"", "shape = \"cylinder\"\nmoment = [0, 0, 1]"),
     "magnet.shape: give the magnet by its moment"),
    (lambda s: s.replace("orientation = [0.7071068, 0.0, 0.0, 0.7071068]", "orientation = [1, 0, 0, 1]"),
     "magnetometer[1].orientation: norm 1.41421"),
    (lambda s: s.replace("position = [-0.05, -0.1, 0.0]", "position = [-0.05, -0.1]"),
     "magnetometer[1].position: shape (2,), expected (3,)"),
    (lambda s: s.replace("mag_position = [0.0, 0.001]", "mag_position = [0.0, 0.001, 0.1]"),
     "sigma.mag_position: shape (3,), expected (2,)"),
    (lambda s: s.replace("magnet_moment = 0.05", "magnet_momnet = 0.05"), "sigma.magnet_momnet: unknown key"),
    (lambda s: s.replace("earth_field_uT = 49.0", "earth_field_uT = \"49\""), "earth_field_uT: '49', expected"),
    (lambda s: s.replace("[magnet]", "[magnet\n"), "invalid TOML"),
    (lambda s: s + "\ncalibration = \"missing.toml\"\n", "sigma.calibration: unknown key"),  # in [sigma]
    (lambda s: "calibration = \"missing.toml\"\n" + s, "missing.toml: no such file"),
])
def test_setup_file_errors_name_file_and_key(tmp_path, edit, message):
    path = write(tmp_path, edit(SETUP))
    with pytest.raises(InputError) as info:
        read_setup_file(path)
    assert str(info.value).startswith(str(path)) and message in str(info.value), str(info.value)


def test_toml_syntax_error_names_the_line(tmp_path):
    path = write(tmp_path, SETUP.replace("[magnet]", "[magnet"))
    with pytest.raises(InputError, match=r"at line 12, column 8"):
        read_setup_file(path)


@pytest.mark.parametrize("content, message", [
    (b"earth_field_uT = 49.0\n# \xff\xfe\n", "not UTF-8 text"),
    (b"a = " + b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b"\x00\x01\x02", "invalid TOML"),
    (b"earth_field_uT = 49.0\nearth_field_uT = 50.0\n", "invalid TOML"),
])
def test_hostile_toml_refused_with_one_message(tmp_path, content, message):
    path = tmp_path / "setup.toml"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        read_setup_file(path)


def test_oversized_toml_refused_before_parsing(tmp_path):
    path = tmp_path / "huge.toml"
    with open(path, "wb") as fh:
        fh.truncate(64 * 2**20)  # sparse: 64 MB declared, nothing to parse
    with pytest.raises(InputError, match="too large for a configuration file"):
        read_setup_file(path)


# --------------------------------------------------------------------------- /setup/sigma/mag_map


def _with_map(rec, sigma_map):
    rec.setup.sigma["mag_map"] = sigma_map
    return rec


def test_mag_map_round_trip_and_info(tmp_path, capsys):
    rec = synthetic_recording()
    L = rec.setup.n_mag
    sigma_map = np.linspace(0.001, 0.003, 9 * L).reshape(L, 3, 3)
    path = tmp_path / "r.h5"
    write_recording(path, _with_map(rec, sigma_map))
    back = read_recording(path)
    np.testing.assert_array_equal(back.setup.sigma["mag_map"], sigma_map)
    np.testing.assert_array_equal(mag_map_prior_sigma(back.setup), sigma_map.reshape(L, 9))
    np.testing.assert_array_equal(back.setup.subset([2]).sigma["mag_map"], sigma_map[[2]])
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/setup/sigma/mag_map" in out and " 0.300" in out  # the last entry, 0.3 %
    assert main(["info", "--json", str(path)]) == 0
    import json
    assert np.allclose(json.loads(capsys.readouterr().out)["mag_map_sigma"], sigma_map)


@pytest.mark.parametrize("value, message", [
    (np.full((3, 3, 3), 0.01), r"/setup/sigma/mag_map: shape \(3, 3, 3\), expected \(L, 3, 3\) with L = 4"),
    (np.full((4, 3, 3), 0.0), r"/setup/sigma/mag_map: 0 at index \(0, 0, 0\), expected positive"),
    (np.full((4, 9), 0.01), r"/setup/sigma/mag_map: shape \(4, 9\)"),
])
def test_mag_map_malformed_refused(tmp_path, value, message):
    with pytest.raises(InputError, match=message):
        write_recording(tmp_path / "r.h5", _with_map(synthetic_recording(), value))


def test_map_prior_without_mag_map_is_the_scalar_prior_diagonal():
    setup = synthetic_recording().setup
    setup.sigma = {"mag_gain": 0.004, "mag_orientation": 0.01}
    expected = np.sqrt(np.diag(map_prior_covariance(0.004, 0.01)))
    np.testing.assert_allclose(mag_map_prior_sigma(setup), np.tile(expected, (setup.n_mag, 1)))


def test_both_estimators_take_the_mag_map_prior():
    setup = synthetic_recording().setup
    L = setup.n_mag
    sigma_map = np.random.default_rng(0).uniform(0.001, 0.01, size=(L, 3, 3))
    setup.sigma = {"mag_gain": 0.004, "mag_orientation": 0.01, "magnet_moment": 0.03, "mag_map": sigma_map}
    np.testing.assert_allclose(calibration_prior(setup)[:-1], sigma_map.ravel())
    graph = prior_factors(setup, CalibrationLayout(maps=True), setup_sigmas(setup))
    for l in range(L):
        np.testing.assert_allclose(graph.at(l).noiseModel().sigmas(), sigma_map[l].ravel())


def test_mag_map_prior_makes_the_smoother_estimate_the_maps_whatever_mag_gain_says():
    """A calibration's mag_map replaces mag_gain: the maps are estimated even where mag_gain is 0.

    (The import writes mag_map next to a setup's mag_gain, which a setup may declare exact.)
    With neither a positive mag_gain nor a mag_map the maps stay fixed.
    """
    from fgtrack.smoother.options import SmootherOptions
    from fgtrack.smoother.problem import build_problem
    from fgtrack.smoother.run import _initial_guess
    from factors import keys

    rec = synthetic_recording()
    L = rec.setup.n_mag
    sigma_map = np.full((L, 3, 3), 0.002)
    rec.setup.sigma = {"mag_gain": 0.0, "mag_orientation": 0.01, "mag_map": sigma_map}
    assert CalibrationLayout.of(setup_sigmas(rec.setup), "full").maps
    assert not CalibrationLayout.of(setup_sigmas(rec.setup), "geometry").maps
    problem = build_problem(rec, _initial_guess(rec, None), SmootherOptions())
    assert all(problem.values.exists(keys.mag_calibration(l)) for l in range(L))
    del rec.setup.sigma["mag_map"]
    assert not CalibrationLayout.of(setup_sigmas(rec.setup), "full").maps


@pytest.mark.slow
def test_smoother_estimates_the_maps_within_the_mag_map_prior_in_condition_2():
    """End to end: a calibration's mag_map over a setup whose mag_gain is 0 makes the smoother estimate the maps.

    Their posterior 1-sigma is reported and no wider than the prior; the estimates stay within
    a few prior sigmas of the identity (condition 2 hardly informs them). The magnet offset,
    which the hand still relative to the trunk cannot separate from the hand's position,
    keeps most of its prior sigma.
    """
    import dataclasses

    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.smoother import SmootherOptions, run_smoother
    from fgtrack.types import Extra

    rec = simulate(SimulationOptions(condition=2, seed=3, duration=30.0, mag_unit="uT"))
    L = rec.setup.n_mag
    sigma_map = np.where(np.eye(3, dtype=bool), 0.0005, 0.0016) * np.ones((L, 1, 1))
    rec.setup = dataclasses.replace(rec.setup, sigma={**rec.setup.sigma, "mag_gain": 0.0, "mag_map": sigma_map})
    est = run_smoother(rec, SmootherOptions(calibration_covariance=True))
    post = est.extra[Extra.CALIBRATION_SIGMA + "mag_gain"]
    assert post.shape == (L, 3, 3) and np.all(post <= sigma_map * 1.001)
    d = est.extra[Extra.CALIBRATION + "mag_gain"] - np.eye(3)
    assert np.any(d != 0.0) and np.all(np.abs(d) <= 4 * sigma_map)
    prior_m = float(rec.setup.sigma["magnet_position"])
    assert np.all(est.extra[Extra.CALIBRATION_SIGMA + "magnet_position"] >= 0.7 * prior_m)
