"""The reproduce runner: specs, resume, failures, table, process pool, Dask, and a tiny real run."""

import csv
import io
import json
import os

import numpy as np
import pytest
from synthetic_data import make_recording, truth_estimate

from fgtrack.cli import main
from fgtrack.errors import InputError
from fgtrack.experiment import (METHODS, TrialOutcome, TrialSpec, aggregate, load_series, make_specs,
                                reproduce, run_result)

CALLS = []


def fake_trial(spec: TrialSpec) -> TrialOutcome:
    """A fast stand-in for the real trial: known position errors per condition, method and configuration.

    Position error (mm) = condition + (2 if smoother else 0) + (10 if one magnetometer) + trial index.
    """
    CALLS.append(spec.name)
    rec = make_recording(duration=spec.duration, rate=20.0, n_mag=max(spec.mag_configs),
                         snr_on=lambda t: (t % 4.0) < 1.0)
    runs, estimates = [], {}
    for n in spec.mag_configs:
        r = rec if n == rec.setup.n_mag else rec.select_magnetometers([spec.single_mag])
        for m in METHODS:
            est = truth_estimate(r, method=m)
            err_mm = spec.condition + (2.0 if m == "smoother" else 0.0) + (10.0 if n == 1 else 0.0) + spec.trial
            est.p_tb = est.p_tb + [1e-3 * err_mm, 0.0, 0.0]
            runs.append(run_result(r, est, m, n, 0.01, spec.skip))
            estimates[(m, n)] = est
    data = {"recording": rec, "estimates": estimates} if spec.keep_data else None
    return TrialOutcome(spec=spec, runs=runs, data=data)


def failing_trial(spec: TrialSpec) -> TrialOutcome:
    if spec.trial == 1:
        raise RuntimeError("boom")
    return fake_trial(spec)


TINY = dict(duration=8.0, skip=2.0, progress=False)


def test_specs_seeds_and_names():
    specs = make_specs(trials=2, conditions=(1, 3), duration=12.0, skip=2.0, seed_offset=100)
    assert [s.name for s in specs] == ["condition1-trial00", "condition1-trial01",
                                       "condition3-trial00", "condition3-trial01"]
    assert [s.seed for s in specs] == [100, 101, 100, 101]
    assert [s.keep_data for s in specs] == [True, False, True, False]
    assert TrialSpec.from_dict(json.loads(json.dumps(specs[0].to_dict()))) == specs[0]
    with pytest.raises(InputError):
        make_specs(trials=1, duration=5.0, skip=10.0)


def test_runner_writes_table_and_resumes(tmp_path):
    CALLS.clear()
    s = reproduce(tmp_path, trials=2, conditions=(1, 2), jobs=1, trial_fn=fake_trial, **TINY)
    assert sorted(CALLS) == sorted(s.ran) and len(s.ran) == 4 and not s.failed and not s.resumed
    trials = tmp_path / "trials"
    assert sorted(p.name for p in trials.glob("*.json")) == [
        "condition1-trial00.json", "condition1-trial01.json", "condition2-trial00.json", "condition2-trial01.json"]
    doc = json.loads((trials / "condition1-trial01.json").read_text())
    assert doc["spec"]["seed"] == 1 and len(doc["runs"]) == 4
    assert {(r["method"], r["n_mag"]) for r in doc["runs"]} == {("ekf", 4), ("smoother", 4), ("ekf", 1), ("smoother", 1)}

    # table: mean +- std over trials (errors trial 0 and trial 1 differ by 1 mm)
    rows = {(r["condition"], r["n_mag"], r["method"]): r for r in s.rows}
    r = rows[(2, 1, "smoother")]
    assert r["n_trials"] == 2
    assert r["pos_rms_mm_mean"] == pytest.approx(2 + 2 + 10 + 0.5, abs=0.01)
    assert r["pos_rms_mm_std"] == pytest.approx(np.std([14, 15], ddof=1), abs=0.01)
    assert r["snr_below_pct_mean"] == pytest.approx(100 * 5 / 6, abs=2.0)  # 1 s of 2..8 s above
    md = (tmp_path / "table.md").read_text()
    assert "| 2 (varying trunk, static hand) | 1 | smoother | 2 | 14.5 ± 0.7 |" in md
    with open(tmp_path / "table.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == 8 and float(csv_rows[0]["pos_rms_mm_mean"]) == pytest.approx(1.5, abs=0.01)
    assert [k for k in s.files if k.startswith("timeseries")] == [
        "timeseries_condition1_4mag", "timeseries_condition1_1mag", "timeseries_condition2_4mag",
        "timeseries_condition2_1mag"]
    for path in s.files.values():
        assert os.path.getsize(path) > 0
    assert (tmp_path / "runs" / "condition1-trial00-smoother-1mag.h5").exists()
    series = load_series(str(trials), make_specs(trials=2, conditions=(1, 2), **{k: TINY[k] for k in ("duration", "skip")})[0])
    assert np.allclose(series[("ekf", 4)]["pos_err_mm"], 1.0, atol=0.01)

    # resume: nothing to run
    CALLS.clear()
    s2 = reproduce(tmp_path, trials=2, conditions=(1, 2), jobs=1, trial_fn=fake_trial, **TINY)
    assert CALLS == [] and len(s2.resumed) == 4 and s2.rows == s.rows

    # a lost trial file, and a lost figure-data file, are redone; a third trial is added
    (trials / "condition2-trial01.json").unlink()
    (tmp_path / "runs" / "condition1-trial00-ekf-4mag.h5").unlink()
    CALLS.clear()
    s3 = reproduce(tmp_path, trials=3, conditions=(1, 2), jobs=1, trial_fn=fake_trial, **TINY)
    assert sorted(CALLS) == ["condition1-trial00", "condition1-trial02", "condition2-trial01", "condition2-trial02"]
    assert len(s3.completed) == 6


def test_runner_refuses_results_of_other_options(tmp_path):
    reproduce(tmp_path, trials=1, conditions=(1,), jobs=1, trial_fn=fake_trial, figures=False, **TINY)
    with pytest.raises(InputError, match="other options: duration"):
        reproduce(tmp_path, trials=1, conditions=(1,), jobs=1, trial_fn=fake_trial, figures=False,
                  duration=9.0, skip=2.0, progress=False)


def test_failed_trials_are_reported_and_retried(tmp_path, capsys):
    s = reproduce(tmp_path, trials=2, conditions=(3,), jobs=1, trial_fn=failing_trial, figures=False, **TINY)
    assert list(s.failed) == ["condition3-trial01"] and "boom" in s.failed["condition3-trial01"]
    assert s.completed == ["condition3-trial00"]
    assert (tmp_path / "trials" / "condition3-trial01.error.txt").exists()
    assert "condition3-trial01: failed: RuntimeError: boom" in capsys.readouterr().err
    CALLS.clear()
    s2 = reproduce(tmp_path, trials=2, conditions=(3,), jobs=1, trial_fn=fake_trial, figures=False, **TINY)
    assert CALLS == ["condition3-trial01"] and not s2.failed
    assert not (tmp_path / "trials" / "condition3-trial01.error.txt").exists()


def test_process_pool_gives_the_same_results(tmp_path):
    a = reproduce(tmp_path / "a", trials=1, conditions=(1, 2), jobs=1, trial_fn=fake_trial, figures=False, **TINY)
    b = reproduce(tmp_path / "b", trials=1, conditions=(1, 2), jobs=2, trial_fn=fake_trial, figures=False, **TINY)
    assert sorted(b.ran) == ["condition1-trial00", "condition2-trial00"]
    assert a.rows == b.rows


def test_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        s = reproduce(tmp_path, trials=1, conditions=(1, 3), scheduler=cluster.scheduler_address,
                      trial_fn=fake_trial, **TINY)
    assert sorted(s.ran) == ["condition1-trial00", "condition3-trial00"] and not s.failed
    assert (tmp_path / "trials" / "condition3-trial00.json").exists()
    assert "boxplot_4mag" in s.files and "boxplot_1mag" in s.files


def test_dask_unreachable_scheduler_is_an_input_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr("fgtrack.experiment.DASK_CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(InputError, match="cannot connect"):
        reproduce(tmp_path, trials=1, conditions=(1,), scheduler="tcp://127.0.0.1:9", trial_fn=fake_trial,
                  figures=False, **TINY)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_draws_on_a_terminal_only():
    from fgtrack.progress import progress_bar

    tty, pipe = _Terminal(), io.StringIO()
    for stream in (tty, pipe):
        with progress_bar(3, "reproduce", unit="trial", stream=stream) as bar:
            bar.update(1)
            bar.message("a message")
            bar.update(2)
    assert "0/3" in tty.getvalue() and "a message" in tty.getvalue()
    assert pipe.getvalue() == "a message\n"        # no bar in a pipe or a log; messages still shown
    quiet = _Terminal()
    with progress_bar(3, "reproduce", enabled=False, stream=quiet) as bar:
        bar.update(3)
    assert quiet.getvalue() == ""


def test_aggregate_single_trial_has_zero_std():
    doc = {"spec": {"condition": 1}, "runs": [{"n_mag": 4, "method": "ekf", "runtime_s": 1.0,
                                               "evaluation": {"pos_rms_mm": 3.0, "snr_below_fraction": 0.5}}]}
    (row,) = aggregate([doc])
    assert row["pos_rms_mm_mean"] == 3.0 and row["pos_rms_mm_std"] == 0.0
    assert row["snr_below_pct_mean"] == 50.0 and row["rel_rms_deg_mean"] is None


def _have_estimators():
    try:
        import fgtrack.ekf
        import fgtrack.simulation
        import fgtrack.smoother
    except ImportError:
        return False
    return all(hasattr(m, f) for m, f in ((fgtrack.ekf, "run_ekf"), (fgtrack.smoother, "run_smoother"),
                                          (fgtrack.simulation, "simulate")))


@pytest.mark.skipif(not _have_estimators(), reason="the EKF, the smoother or the simulator is not there yet")
def test_reproduce_cli_tiny_real_run(tmp_path, capsys):
    out = tmp_path / "repro"
    rc = main(["reproduce", "-o", str(out), "--trials", "1", "--duration", "12", "--skip", "2",
               "--conditions", "3", "--jobs", "1", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "| 3 (varying trunk and hand) | 4 | EKF | 1 |" in captured.out
    doc = json.loads((out / "trials" / "condition3-trial00.json").read_text())
    for run in doc["runs"]:
        assert run["evaluation"]["coverage"] == pytest.approx(1.0, abs=0.01)
        assert run["evaluation"]["pos_rms_mm"] is not None
    assert (out / "figures" / "timeseries-condition3-1mag.png").stat().st_size > 0
