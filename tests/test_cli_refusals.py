"""Options that do not apply to a recording are refused with one line and exit status 2, before any work."""

import pytest

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.recording import write_recording
from fgtrack.simulation import SimulationOptions, simulate_trunk_only


@pytest.fixture(scope="module")
def trunk_only(tmp_path_factory):
    path = tmp_path_factory.mktemp("trunk") / "t.h5"
    write_recording(path, simulate_trunk_only(SimulationOptions(condition=2, seed=0, duration=6.0, n_mag=1)))
    return path


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err


@pytest.mark.parametrize("args, word", [(["smooth", "--covariance"], "--covariance"),
                                        (["smooth", "--calibrate", "geometry"], "--calibrate"),
                                        (["filter", "--kinematics", "paper"], "--kinematics"),
                                        (["filter", "--geometry", "consider"], "--geometry")])
def test_hand_pose_options_are_refused_on_a_trunk_only_recording(trunk_only, tmp_path, capsys, args, word):
    out = tmp_path / "e.h5"
    assert main([args[0], str(trunk_only), "-o", str(out), *args[1:]]) == 2
    _one_line_error(capsys, "trunk-only", word)
    assert not out.exists()


def test_calibrate_refuses_a_figure_format_before_calibrating(trunk_only, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    assert main(["calibrate", "magnetometers", str(trunk_only), "-o", str(out), "--figure", str(tmp_path / "f.xyz")]) == 2
    _one_line_error(capsys, "f.xyz", "figure format")
    assert not out.exists()


def test_c3d_import_refuses_a_trunk_only_recording(trunk_only):
    from fgtrack.c3d_import import import_c3d
    from fgtrack.recording import read_recording

    with pytest.raises(InputError, match="trunk-only"):
        import_c3d("absent.c3d", "absent.toml", read_recording(trunk_only))
