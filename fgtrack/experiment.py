"""The paper's experiment in simulation: trial specs, parallel execution, resume, table, figures.

Kortier et al. ran three movement conditions (1: static trunk, varying hand;
2: varying trunk, static hand; 3: both varying), five 70-s trials each, discarded
the first 10 s, and reported mean +- std over trials. :func:`reproduce` does the
same on simulated trials, for four and for one magnetometer and for both
estimators (the EKF, and the smoother initialised from that EKF):

1. one :class:`TrialSpec` per condition x trial (seed = ``seed_offset`` + trial index);
2. each pending trial runs in a worker process (``concurrent.futures`` with the
   spawn start method) or on a Dask cluster (``scheduler``); a trial function
   takes a spec, a plain frozen dataclass, and returns a :class:`TrialOutcome`
   (numbers, numpy arrays and fgtrack dataclasses: picklable, no gtsam objects);
3. the parent stores each outcome under ``DIR/trials/`` (``NAME.npz`` with the
   error series for the box plots, then ``NAME.json``, the completion marker) and,
   for the first trial of each condition, the recording and the estimates under
   ``DIR/runs/`` (for the time-series figures, and for ``fgtrack plot``/``evaluate``);
4. a rerun with the same ``DIR`` skips trials whose JSON exists (and refuses a DIR
   whose trials were made with other options);
5. the table (``DIR/table.md``, ``DIR/table.csv``, ``DIR/results.json``) and the
   figures (``DIR/figures/``) are made from everything in ``DIR/trials``.

Files under DIR
---------------
``trials/conditionC-trialTT.json``
    ``{"format": "fgtrack-reproduce-trial", "format_version": 1, "spec": {...},
    "fgtrack_version": ..., "runs": [{"n_mag", "method", "runtime_s",
    "evaluation": EvaluationResult.to_dict()}, ...]}``
``trials/conditionC-trialTT.npz``
    ``{method}_{n}mag_{pos_err_mm|rel_err_deg|glob_err_deg}`` arrays (covered samples after the skip).
``runs/conditionC-trial00-recording.h5``, ``runs/conditionC-trial00-{method}-{n}mag.h5``
``table.md``, ``table.csv``, ``results.json``
``figures/errors-boxplot-{n}mag.png``, ``figures/timeseries-conditionC-{n}mag.png``
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import secrets
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from fgtrack.errors import InputError
from fgtrack.files import write_text_atomically
from fgtrack.progress import progress_bar

CONDITIONS = (1, 2, 3)
CONDITION_NAMES = {1: "static trunk, varying hand", 2: "varying trunk, static hand", 3: "varying trunk and hand"}
MAG_CONFIGS = (4, 1)
METHODS = ("ekf", "smoother")
METHOD_NAMES = {"ekf": "EKF", "smoother": "smoother"}
TRIAL_FORMAT = "fgtrack-reproduce-trial"
TRIAL_FORMAT_VERSION = 1
#: Error series stored per run for the box plots.
SERIES_KEYS = ("pos_err_mm", "rel_err_deg", "glob_err_deg")
#: Table columns: (title, evaluation key, scale).
TABLE_COLUMNS = (
    ("position RMS [mm]", "pos_rms_mm", 1.0),
    ("relative orientation RMS [deg]", "rel_rms_deg", 1.0),
    ("global orientation RMS [deg]", "glob_rms_deg", 1.0),
    ("SNR < 0.5 dB [% of time]", "snr_below_fraction", 100.0),
)
#: Further columns of the CSV only.
CSV_EXTRA_COLUMNS = (("pos_p95_mm", 1.0), ("coverage", 1.0), ("nees_mean", 1.0), ("runtime_s", 1.0))
#: Seconds to wait for a Dask scheduler to answer.
DASK_CONNECT_TIMEOUT_S = 20.0


# --------------------------------------------------------------------------- specs and outcomes


@dataclass(frozen=True)
class TrialSpec:
    """One simulated trial and what to run on it (plain values only: it crosses process boundaries).

    Attributes
    ----------
    condition : int
        1, 2 or 3 (:data:`CONDITION_NAMES`).
    trial : int
        Index within the condition, from 0.
    seed : int
        The simulator's seed.
    duration : float, s
    skip : float, s
        Left out of the evaluation after the start.
    mag_configs : tuple of int
        Magnetometer counts to run: the simulated count (all of them) and 1
        (magnetometer ``single_mag`` only, the primary unit nearest the right shoulder).
    single_mag : int
    keep_data : bool
        Return the recording and the estimates (for the time-series figures).
    """

    condition: int
    trial: int
    seed: int
    duration: float = 70.0
    skip: float = 10.0
    mag_configs: tuple = MAG_CONFIGS
    single_mag: int = 0
    keep_data: bool = False

    @property
    def name(self) -> str:
        return f"condition{self.condition}-trial{self.trial:02d}"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["mag_configs"] = list(self.mag_configs)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrialSpec":
        d = dict(d)
        d["mag_configs"] = tuple(d["mag_configs"])
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})

    def same_experiment(self, other: "TrialSpec") -> bool:
        """Equal in everything that changes the results (``keep_data`` does not)."""
        return dataclasses.replace(self, keep_data=False) == dataclasses.replace(other, keep_data=False)


@dataclass
class RunResult:
    """One estimator on one magnetometer configuration of a trial."""

    n_mag: int
    method: str
    runtime_s: float
    evaluation: dict
    series: dict = field(default_factory=dict)  #: SERIES_KEYS -> (K,) arrays


@dataclass
class TrialOutcome:
    """What a trial function returns.

    ``data`` (only when ``spec.keep_data``): ``{"recording": Recording, "estimates":
    {(method, n_mag): Estimate}}``.
    """

    spec: TrialSpec
    runs: list
    data: dict | None = None

    def to_json(self) -> dict:
        from fgtrack import __version__

        return {
            "format": TRIAL_FORMAT,
            "format_version": TRIAL_FORMAT_VERSION,
            "fgtrack_version": __version__,
            "spec": self.spec.to_dict(),
            "runs": [{"n_mag": r.n_mag, "method": r.method, "runtime_s": r.runtime_s, "evaluation": r.evaluation}
                     for r in self.runs],
        }


def make_specs(trials: int = 5, conditions: Sequence[int] = CONDITIONS, duration: float = 70.0,
               skip: float = 10.0, seed_offset: int = 0, mag_configs: Sequence[int] = MAG_CONFIGS,
               figures: bool = True) -> list[TrialSpec]:
    """The trial specs of one experiment, condition-major; trial 0 of each condition keeps its data for figures."""
    if trials < 1:
        raise InputError(f"--trials: {trials}, expected at least 1")
    if duration <= skip:
        raise InputError(f"--duration: {duration:g} s, expected more than the {skip:g} s skipped")
    for c in conditions:
        if c not in CONDITION_NAMES:
            raise InputError(f"--conditions: {c}, expected 1, 2 or 3")
    return [TrialSpec(condition=int(c), trial=k, seed=int(seed_offset) + k, duration=float(duration),
                      skip=float(skip), mag_configs=tuple(int(m) for m in mag_configs),
                      keep_data=bool(figures and k == 0))
            for c in conditions for k in range(trials)]


# --------------------------------------------------------------------------- the default trial function


def magnetometer_subset(n_total: int, n_mag: int, single_mag: int = 0) -> list[int]:
    """Indices used for a configuration of ``n_mag`` magnetometers out of ``n_total``."""
    if n_mag >= n_total:
        return list(range(n_total))
    if n_mag == 1:
        return [single_mag]
    return list(range(n_mag))


def run_trial(spec: TrialSpec) -> TrialOutcome:
    """Simulate the trial, run the EKF and the smoother (initialised from that EKF) per configuration, evaluate."""
    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate
    from fgtrack.smoother import run_smoother

    rec = simulate(SimulationOptions(condition=spec.condition, seed=spec.seed, duration=spec.duration,
                                     n_mag=max(spec.mag_configs)))
    runs, estimates = [], {}
    for n in spec.mag_configs:
        sub = magnetometer_subset(rec.setup.n_mag, n, spec.single_mag)
        r = rec if len(sub) == rec.setup.n_mag else rec.select_magnetometers(sub)
        t0 = time.perf_counter()
        ekf = run_ekf(r)
        t1 = time.perf_counter()
        sm = run_smoother(r, initial=ekf)
        t2 = time.perf_counter()
        for method, est, dt in (("ekf", ekf, t1 - t0), ("smoother", sm, t2 - t1)):
            runs.append(run_result(r, est, method, n, dt, spec.skip))
            estimates[(method, n)] = est
    data = {"recording": rec, "estimates": estimates} if spec.keep_data else None
    return TrialOutcome(spec=spec, runs=runs, data=data)


def run_result(recording, estimate, method: str, n_mag: int, runtime_s: float, skip: float) -> RunResult:
    """Evaluate one estimate into a :class:`RunResult` (with its covered error series)."""
    from fgtrack.evaluation import evaluate

    ev = evaluate(recording, estimate, skip=skip)
    s, c = ev.series, ev.series.covered
    series = {k: np.asarray(getattr(s, k)[c], dtype=np.float32) for k in SERIES_KEYS}
    return RunResult(n_mag=n_mag, method=method, runtime_s=float(runtime_s), evaluation=ev.to_dict(), series=series)


# --------------------------------------------------------------------------- the runner


@dataclass
class ReproduceSummary:
    """What :func:`reproduce` did and wrote."""

    out_dir: str
    completed: list            #: names of the trials with results (run now or before)
    ran: list                  #: names run in this call
    resumed: list              #: names found finished and skipped
    failed: dict               #: name -> error message
    rows: list                 #: table rows (see :func:`aggregate`)
    files: dict                #: what -> path (table_md, table_csv, results_json, figures...)


TrialFunction = Callable[[TrialSpec], TrialOutcome]


def reproduce(
    out_dir,
    trials: int = 5,
    conditions: Sequence[int] = CONDITIONS,
    duration: float = 70.0,
    skip: float = 10.0,
    seed_offset: int = 0,
    mag_configs: Sequence[int] = MAG_CONFIGS,
    jobs: int | None = None,
    scheduler: str | None = None,
    figures: bool = True,
    progress: bool = True,
    trial_fn: TrialFunction | None = None,
    log=None,
) -> ReproduceSummary:
    """Run (or resume) the experiment and write the table and the figures.

    Parameters
    ----------
    out_dir : path
    trials, conditions, duration, skip, seed_offset, mag_configs
        The experiment (:func:`make_specs`).
    jobs : int, optional
        Worker processes (default: the number of CPUs); 1 runs in this process.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``): run the trials there
        instead (the workers need fgtrack installed; they return results, they
        write nothing).
    figures : bool
        Draw the box plots and the time-series figures.
    progress : bool
        Progress bar on stderr, drawn on a terminal only (:func:`fgtrack.progress.progress_bar`).
    trial_fn : callable, optional
        ``TrialSpec -> TrialOutcome``, default :func:`run_trial`; must be
        importable by reference for the process pool or Dask (a module-level function).
    log : stream, optional
        Where messages go (default stderr).

    Returns
    -------
    ReproduceSummary

    Raises
    ------
    InputError
        Bad options, or ``out_dir`` holds trials made with other options.
    """
    out_dir = os.fspath(out_dir)
    trial_fn = run_trial if trial_fn is None else trial_fn
    log = sys.stderr if log is None else log
    specs = make_specs(trials, conditions, duration, skip, seed_offset, mag_configs, figures)
    trials_dir = os.path.join(out_dir, "trials")
    runs_dir = os.path.join(out_dir, "runs")
    os.makedirs(trials_dir, exist_ok=True)

    pending, resumed = [], []
    for spec in specs:
        if _finished(spec, trials_dir, runs_dir):
            resumed.append(spec.name)
        else:
            pending.append(spec)

    bar = progress_bar(len(pending), "reproduce", unit="trial", enabled=progress, stream=log)
    say = bar.message
    if resumed:
        say(f"resuming: {len(resumed)} of {len(specs)} trials already in {trials_dir}")
    ran, failed = [], {}

    def handle(spec: TrialSpec, outcome: TrialOutcome | None, error: str | None) -> None:
        if error is None:
            try:
                store_outcome(outcome, trials_dir, runs_dir, log=say)
                ran.append(spec.name)
            except InputError as exc:
                error = str(exc)
        error_path = os.path.join(trials_dir, spec.name + ".error.txt")
        if error is not None:
            failed[spec.name] = error
            write_text_atomically(error_path, error)
            last = error.strip().splitlines()[-1] if error.strip() else "unknown error"
            say(f"{spec.name}: failed: {last} (details in {error_path})")
        elif os.path.exists(error_path):
            os.remove(error_path)
        bar.set_postfix_str(spec.name, refresh=False)
        bar.update(1)

    try:
        if pending:
            if scheduler:
                _run_dask(scheduler, trial_fn, pending, handle)
            elif (jobs or os.cpu_count() or 1) <= 1 or len(pending) == 1:
                for spec in pending:
                    outcome, error = _call(trial_fn, spec)
                    handle(spec, outcome, error)
            else:
                _run_pool(min(jobs or os.cpu_count() or 1, len(pending)), trial_fn, pending, handle)
    finally:
        bar.close()

    completed = [s.name for s in specs if os.path.exists(_json_path(trials_dir, s))]
    docs = [load_trial(_json_path(trials_dir, s)) for s in specs if s.name in completed]
    rows = aggregate(docs)
    files = write_tables(out_dir, rows, specs, failed)
    if figures and docs:
        files.update(write_figures(out_dir, specs, trials_dir, runs_dir, log=log))
    return ReproduceSummary(out_dir=out_dir, completed=completed, ran=ran, resumed=resumed, failed=failed,
                            rows=rows, files=files)


def _call(trial_fn: TrialFunction, spec: TrialSpec):
    """Run one trial in this process; (outcome, None) or (None, traceback text)."""
    try:
        return trial_fn(spec), None
    except KeyboardInterrupt:
        raise
    except Exception:  # noqa: BLE001 - a failed trial is reported, the others go on
        return None, traceback.format_exc()


def _run_pool(jobs: int, trial_fn: TrialFunction, specs: list, handle) -> None:
    import concurrent.futures as cf
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)
    try:
        futures = {pool.submit(_call, trial_fn, spec): spec for spec in specs}
        for fut in cf.as_completed(futures):
            spec = futures[fut]
            try:
                outcome, error = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. a worker killed (BrokenProcessPool)
                outcome, error = None, f"{type(exc).__name__}: {exc}"
            handle(spec, outcome, error)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_dask(address: str, trial_fn: TrialFunction, specs: list, handle) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise InputError("--scheduler: needs dask.distributed (pip install 'fgtrack[cluster]')") from exc
    try:
        client = Client(address, timeout=f"{DASK_CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler {address}: cannot connect ({exc})") from exc
    futures: dict = {}
    try:
        token = secrets.token_hex(4)
        futures = {client.submit(_call, trial_fn, spec, key=f"fgtrack-{spec.name}-{token}", pure=False): spec
                   for spec in specs}
        for fut in as_completed(list(futures)):
            spec = futures[fut]
            try:
                outcome, error = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker lost, etc.
                outcome, error = None, f"{type(exc).__name__}: {exc}"
            handle(spec, outcome, error)
    except BaseException:
        if futures:
            client.cancel(list(futures))
        raise
    finally:
        client.close()


# --------------------------------------------------------------------------- storage


def _json_path(trials_dir: str, spec: TrialSpec) -> str:
    return os.path.join(trials_dir, spec.name + ".json")


def _data_paths(runs_dir: str, spec: TrialSpec) -> dict:
    """Recording and estimate files kept for a figure trial: key -> path."""
    paths = {"recording": os.path.join(runs_dir, f"{spec.name}-recording.h5")}
    for n in spec.mag_configs:
        for m in METHODS:
            paths[(m, n)] = os.path.join(runs_dir, f"{spec.name}-{m}-{n}mag.h5")
    return paths


def _finished(spec: TrialSpec, trials_dir: str, runs_dir: str) -> bool:
    """Is the trial done (and its figure data there if it keeps data)? Refuses results of other options."""
    path = _json_path(trials_dir, spec)
    if not os.path.exists(path):
        return False
    doc = load_trial(path)
    done = TrialSpec.from_dict(doc["spec"])
    if not done.same_experiment(spec):
        diff = ", ".join(f"{f.name} {getattr(done, f.name)!r} (now {getattr(spec, f.name)!r})"
                         for f in dataclasses.fields(spec) if f.name != "keep_data"
                         and getattr(done, f.name) != getattr(spec, f.name))
        raise InputError(f"{path}: made with other options: {diff}; use another output directory or remove it")
    if spec.keep_data and not all(os.path.exists(p) for p in _data_paths(runs_dir, spec).values()):
        return False
    return True


def load_trial(path) -> dict:
    """A trial's JSON document (validated loosely: format and keys)."""
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg}); remove it to rerun that trial") from exc
    if not isinstance(doc, dict) or doc.get("format") != TRIAL_FORMAT or "spec" not in doc or "runs" not in doc:
        raise InputError(f"{path}: not an fgtrack reproduce trial file; remove it to rerun that trial")
    return doc


def store_outcome(outcome: TrialOutcome, trials_dir: str, runs_dir: str, log=print) -> None:
    """Write a trial's series, kept data and finally its JSON (the completion marker)."""
    spec = outcome.spec
    os.makedirs(trials_dir, exist_ok=True)
    arrays = {f"{r.method}_{r.n_mag}mag_{k}": np.asarray(v) for r in outcome.runs for k, v in r.series.items()}
    npz = os.path.join(trials_dir, spec.name + ".npz")
    tmp = f"{npz}.{secrets.token_hex(4)}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, npz)
    if outcome.data is not None:
        _store_data(outcome, runs_dir, log)
    write_text_atomically(_json_path(trials_dir, spec), json.dumps(outcome.to_json(), indent=1, allow_nan=False))


def _store_data(outcome: TrialOutcome, runs_dir: str, log) -> None:
    from fgtrack.recording import write_estimate, write_recording

    os.makedirs(runs_dir, exist_ok=True)
    paths = _data_paths(runs_dir, outcome.spec)
    try:
        write_recording(paths["recording"], outcome.data["recording"])
        for key, est in outcome.data["estimates"].items():
            write_estimate(paths[key], est)
    except InputError as exc:  # e.g. a diverged (non-finite) estimate: the metrics still count
        log(f"{outcome.spec.name}: figure data not kept: {exc}")


def load_series(trials_dir: str, spec: TrialSpec) -> dict:
    """The stored error series of a trial: (method, n_mag) -> {key: array}."""
    path = os.path.join(trials_dir, spec.name + ".npz")
    out: dict = {}
    if not os.path.exists(path):
        return out
    with np.load(path) as z:
        for name in z.files:
            method, mag, key = name.split("_", 2)
            out.setdefault((method, int(mag[:-3])), {})[key] = z[name]
    return out


# --------------------------------------------------------------------------- table


def _mean_std(values: Iterable) -> tuple[float | None, float | None, int]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value) of the values that are not None."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not v.size:
        return None, None, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def aggregate(docs: Sequence[dict]) -> list[dict]:
    """Table rows: mean +- std over trials per condition x magnetometers x method.

    Each row: ``condition``, ``n_mag``, ``method``, ``n_trials`` and for each key of
    :data:`TABLE_COLUMNS` and :data:`CSV_EXTRA_COLUMNS` ``KEY_mean`` and ``KEY_std``
    (scaled: the SNR share in %; None where undefined).
    """
    groups: dict = {}
    for doc in docs:
        cond = int(doc["spec"]["condition"])
        for run in doc["runs"]:
            groups.setdefault((cond, int(run["n_mag"]), run["method"]), []).append(run)
    order = {m: i for i, m in enumerate(METHODS)}
    rows = []
    for (cond, n, method) in sorted(groups, key=lambda k: (k[0], -k[1], order.get(k[2], 99), k[2])):
        runs = groups[(cond, n, method)]
        row = {"condition": cond, "n_mag": n, "method": method, "n_trials": len(runs)}
        for _, key, scale in TABLE_COLUMNS:
            row.update(_scaled(key, [r["evaluation"].get(key) for r in runs], scale))
        for key, scale in CSV_EXTRA_COLUMNS:
            vals = [r.get("runtime_s") if key == "runtime_s" else r["evaluation"].get(key) for r in runs]
            row.update(_scaled(key, vals, scale))
        rows.append(row)
    return rows


def _scaled(key: str, values: list, scale: float) -> dict:
    mean, std, _ = _mean_std(values)
    name = "snr_below_pct" if key == "snr_below_fraction" else key
    return {f"{name}_mean": None if mean is None else scale * mean, f"{name}_std": None if std is None else scale * std}


def _column_name(key: str) -> str:
    return "snr_below_pct" if key == "snr_below_fraction" else key


def format_markdown(rows: Sequence[dict], specs: Sequence[TrialSpec] | None = None) -> str:
    """The table in the paper's form (mean +- std over trials) as Markdown."""
    lines = []
    if specs:
        s = specs[0]
        n_trials = max(sp.trial for sp in specs) + 1
        lines += [f"Simulated trials: {n_trials} per condition, {s.duration:g} s each, the first {s.skip:g} s "
                  f"discarded; seeds {s.seed}..{s.seed + n_trials - 1}. Mean ± standard deviation over trials "
                  "of each trial's RMS error; the smoother is initialised from the EKF of the same trial.", ""]
    head = ["condition", "magnetometers", "method", "trials"] + [t for t, _, _ in TABLE_COLUMNS]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(["---"] * 4 + ["---:"] * len(TABLE_COLUMNS)) + "|")
    for r in rows:
        cells = [f"{r['condition']} ({CONDITION_NAMES.get(r['condition'], '?')})", str(r["n_mag"]),
                 METHOD_NAMES.get(r["method"], r["method"]), str(r["n_trials"])]
        for _, key, _ in TABLE_COLUMNS:
            name = _column_name(key)
            m, sd = r[f"{name}_mean"], r[f"{name}_std"]
            digits = 1 if key in ("pos_rms_mm", "snr_below_fraction") else 2
            cells.append("n/a" if m is None else f"{m:.{digits}f} ± {sd:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_csv(rows: Sequence[dict]) -> str:
    """All aggregate columns as CSV (empty cells where undefined)."""
    keys = ["condition", "n_mag", "method", "n_trials"]
    for key in [k for _, k, _ in TABLE_COLUMNS] + [k for k, _ in CSV_EXTRA_COLUMNS]:
        keys += [f"{_column_name(key)}_mean", f"{_column_name(key)}_std"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow(["" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in keys])
    return buf.getvalue()


def write_tables(out_dir: str, rows: list, specs: Sequence[TrialSpec], failed: dict) -> dict:
    """``table.md``, ``table.csv`` and ``results.json`` in ``out_dir``; returns their paths."""
    files = {"table_md": os.path.join(out_dir, "table.md"), "table_csv": os.path.join(out_dir, "table.csv"),
             "results_json": os.path.join(out_dir, "results.json")}
    write_text_atomically(files["table_md"], format_markdown(rows, specs))
    write_text_atomically(files["table_csv"], format_csv(rows))
    from fgtrack import __version__

    doc = {"format": "fgtrack-reproduce", "format_version": 1, "fgtrack_version": __version__,
           "specs": [s.to_dict() for s in specs], "failed": sorted(failed), "rows": rows}
    write_text_atomically(files["results_json"], json.dumps(doc, indent=1, allow_nan=False))
    return files


# --------------------------------------------------------------------------- figures


def write_figures(out_dir: str, specs: Sequence[TrialSpec], trials_dir: str, runs_dir: str, log=None) -> dict:
    """The box plots (Fig. 8) over all stored trials and the time-series figures of the kept trials."""
    from fgtrack.plotting import plot_error_boxes, plot_timeseries, save_figure

    log = sys.stderr if log is None else log
    fig_dir = os.path.join(out_dir, "figures")
    files = {}
    configs = sorted({n for spec in specs for n in spec.mag_configs}, reverse=True)
    series = {spec.name: load_series(trials_dir, spec) for spec in specs}
    for n in configs:  # one figure per magnetometer configuration: their scales differ by orders of magnitude
        groups: dict = {}
        for spec in specs:
            col = groups.setdefault(f"condition {spec.condition}\n({CONDITION_NAMES[spec.condition]})", {})
            for m in METHODS:
                s = series[spec.name].get((m, n))
                if s is not None:
                    box = col.setdefault(METHOD_NAMES[m], {k: [] for k in SERIES_KEYS})
                    for k in SERIES_KEYS:
                        box[k].append(s[k])
        groups = {c: {b: {k: np.concatenate(v[k]) for k in SERIES_KEYS} for b, v in boxes.items()}
                  for c, boxes in groups.items() if boxes}
        if groups:
            path = os.path.join(fig_dir, f"errors-boxplot-{n}mag.png")
            title = f"{n} magnetometer{'s' if n > 1 else ''}: errors of all trials"
            save_figure(plot_error_boxes(groups, title=title), path)
            files[f"boxplot_{n}mag"] = path

    from fgtrack.recording import read_estimate, read_recording

    for spec in specs:
        if not spec.keep_data:
            continue
        paths = _data_paths(runs_dir, spec)
        if not all(os.path.exists(p) for p in paths.values()):
            continue
        rec = None
        for n in spec.mag_configs:
            path = os.path.join(fig_dir, f"timeseries-condition{spec.condition}-{n}mag.png")
            files[f"timeseries_condition{spec.condition}_{n}mag"] = path
            inputs = [paths["recording"]] + [paths[(m, n)] for m in METHODS]
            if _newer_than(path, inputs):  # drawn by an earlier run from the same files
                continue
            rec = read_recording(paths["recording"]) if rec is None else rec
            sub = magnetometer_subset(rec.setup.n_mag, n, spec.single_mag)
            r = rec if len(sub) == rec.setup.n_mag else rec.select_magnetometers(sub)
            ests = [read_estimate(paths[(m, n)]) for m in METHODS]
            title = (f"Condition {spec.condition} ({CONDITION_NAMES[spec.condition]}), trial {spec.trial}, "
                     f"{n} magnetometer{'s' if n > 1 else ''}; first {spec.skip:g} s not shown")
            fig = plot_timeseries(r, ests, labels=[METHOD_NAMES[m] for m in METHODS], skip=spec.skip, title=title)
            save_figure(fig, path)
    return files


def _newer_than(path: str, inputs: Sequence[str]) -> bool:
    """Does ``path`` exist and is it at least as new as every input?"""
    if not os.path.exists(path):
        return False
    mtime = os.path.getmtime(path)
    return all(os.path.getmtime(p) <= mtime for p in inputs)
