"""What the experiment scripts share: running an estimator by name, scoring, tables, timing.

The scripts in ``experiments/`` are run as ``python experiments/NAME.py``, which puts
this folder on ``sys.path``, so they import this module as ``common``. It scores every
estimate through :func:`fgtrack.evaluation.evaluate`, so the figures of every table
follow the definitions of ``fgtrack evaluate``.
"""

from __future__ import annotations

import csv
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

#: The estimators by the names the scripts and their tables use.
ESTIMATORS = ("ekf", "smoother")


def run_estimator(name: str, recording, options=None, initial=None):
    """Run an estimator by name on a recording with its options (None: its defaults).

    Parameters
    ----------
    name : {"ekf", "smoother"}
    recording : fgtrack.types.Recording
    options : EkfOptions or SmootherOptions, optional
    initial : fgtrack.types.Estimate, optional
        The smoother's initial guess (default: it runs the EKF itself); ignored by the EKF.

    Returns
    -------
    fgtrack.types.Estimate
    """
    if name == "ekf":
        from fgtrack.ekf import run_ekf

        return run_ekf(recording, options)
    if name == "smoother":
        from fgtrack.smoother import run_smoother

        return run_smoother(recording, options, initial=initial)
    raise ValueError(f"estimator {name!r}: expected one of {ESTIMATORS}")


@dataclass
class Timed:
    """A result with the wall and CPU time [s] it took."""

    value: object
    wall_s: float
    cpu_s: float


def timed(fn, *args, **kwargs) -> Timed:
    """Call ``fn(*args, **kwargs)`` and measure its wall and process CPU time."""
    w0, c0 = time.perf_counter(), time.process_time()
    value = fn(*args, **kwargs)
    return Timed(value, time.perf_counter() - w0, time.process_time() - c0)


def score(recording, estimate, skip: float) -> dict:
    """The figures the tables report, from :func:`fgtrack.evaluation.evaluate` after ``skip`` s.

    Returns
    -------
    dict
        ``pos_mm``, ``rel_deg``, ``glob_deg`` (RMS), ``nees`` (mean NEES of p_tb, or
        NaN without a covariance) and the whole evaluation as ``evaluation``.
    """
    from fgtrack.evaluation import evaluate

    ev = evaluate(recording, estimate, skip=skip).to_dict()
    nan = float("nan")
    return {"pos_mm": _num(ev.get("pos_rms_mm")), "rel_deg": _num(ev.get("rel_rms_deg")),
            "glob_deg": _num(ev.get("glob_rms_deg")), "nees": _num(ev.get("nees_mean"), nan), "evaluation": ev}


def _num(v, default=float("nan")) -> float:
    return default if v is None else float(v)


def rms(x) -> float:
    """Root mean square of the finite entries (NaN where there are none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def mean_std(values, fmt: str = ".1f") -> str:
    """``"m ± s"`` over the finite values (sample std; ``"m"`` for one value, ``"–"`` for none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return "–"
    if v.size == 1:
        return format(v[0], fmt)
    return f"{format(v.mean(), fmt)} ± {format(v.std(ddof=1), fmt)}"


def markdown_table(header, rows) -> str:
    """A Markdown table; numbers right-aligned (columns whose first row holds a number)."""
    header = [str(h) for h in header]
    rows = [[_cell(c) for c in r] for r in rows]
    numeric = [bool(rows) and _is_number(rows[0][i]) for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join("---:" if n else "---" for n in numeric) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_csv(path, header, rows) -> None:
    """The same table as CSV (numbers as they are, not formatted)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _cell(c) -> str:
    if isinstance(c, float):
        return "–" if not np.isfinite(c) else f"{c:.2f}"
    return str(c)


def _is_number(s: str) -> bool:
    try:
        float(s.replace("±", " ").split()[0])
        return True
    except (ValueError, IndexError):
        return False


@dataclass
class ProcessTiming:
    """One child process: its wall time, the CPU time of it and its children [s], its exit status, output."""

    wall_s: float
    cpu_s: float
    returncode: int
    stdout: str
    stderr: str


def run_process(argv, cwd=None, env=None) -> ProcessTiming:
    """Run a whole command (start-up included) and time it, as a user would experience it."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return ProcessTiming(wall, cpu, proc.returncode, proc.stdout, proc.stderr)


def log(message: str) -> None:
    """A progress message on stderr (tables go to stdout)."""
    print(message, file=sys.stderr, flush=True)
