"""Benchmark of long recordings (issue #6): cost linear in length, memory bounded.

For each recording length (minutes) and each estimator, one fresh subprocess
simulates a condition-3 trial of that length, then runs the estimator on it,
so the process's peak resident memory (``getrusage(RUSAGE_SELF).ru_maxrss``)
belongs to that run alone. Only the estimator is timed: ``ekf`` is
:func:`fgtrack.ekf.run_ekf`; ``smoother`` runs the EKF first (timed separately,
its estimate is the smoother's initial guess) and then
:func:`fgtrack.smoother.run_smoother` with its defaults (overlapping windows
of ``SmootherOptions.window`` s, so its memory should not grow with length).

Printed per run: wall time (and, for the EKF, its CPU time: on a shared
machine the wall time also counts other jobs), time per minute of recording, its ratio to the
shortest run's time per minute (about 1 = linear cost), peak RSS of the whole
process, peak RSS of the estimator's own phase (Linux: VmHWM after resetting it
through /proc/self/clear_refs once the simulation is done; it still counts the
recording held in memory), the simulation's peak RSS, and the position RMS of
p_tb against the reference after the first 10 s (so the long runs are shown to
stay accurate).

Usage: ``python experiments/benchmark_long.py [--minutes 1 5 30]
[--estimators ekf smoother] [--condition 3] [--seed 0]``. The smoother's runs
come after all EKF runs, longest last.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

SKIP_S = 10.0
_MARK = "BENCHMARK_LONG_RESULT "


# --------------------------------------------------------------------------- child

def _maxrss_mb() -> float:
    """Peak RSS of this process so far [MB] (ru_maxrss is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _status_mb(key: str) -> float | None:
    """``VmHWM`` / ``VmRSS`` of this process from /proc [MB], None where unavailable."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Reset this process's VmHWM to its current RSS (Linux >= 4.0); False if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _phase(fn):
    """Run ``fn()``; its result, wall time [s] and the phase's peak RSS [MB] (None if not measurable)."""
    import gc

    gc.collect()
    ok = _reset_peak()
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    return out, seconds, (_status_mb("VmHWM") if ok else None)


def _pos_rms_mm(est, rec) -> float:
    import numpy as np

    m = rec.time - rec.time[0] >= SKIP_S
    d = est.p_tb[m] - rec.reference.p_tb[m]
    return float(1e3 * np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _nbytes(obj) -> float:
    """Size of the numpy arrays in a Recording / Estimate (fields and ``extra``) [MB]."""
    import dataclasses

    import numpy as np

    total, seen = 0, set()

    def add(v):
        nonlocal total
        if isinstance(v, np.ndarray) and id(v) not in seen:
            seen.add(id(v))
            total += v.nbytes
        elif isinstance(v, dict):
            for x in v.values():
                add(x)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            for f in dataclasses.fields(v):
                add(getattr(v, f.name))

    add(obj)
    return total / 2**20


def child(estimator: str, minutes: float, condition: int, seed: int) -> dict:
    """One run in this process: simulate, then the estimator; the measurements as a dict."""
    from fgtrack.ekf import run_ekf
    from fgtrack.simulation import SimulationOptions, simulate

    out = {"estimator": estimator, "minutes": minutes, "rss_after_import_mb": _status_mb("VmRSS")}
    t0 = time.perf_counter()
    rec = simulate(SimulationOptions(condition=condition, seed=seed, duration=60.0 * minutes))
    out["sim_seconds"] = time.perf_counter() - t0
    out["sim_peak_mb"] = _maxrss_mb()
    out["samples"] = int(rec.n)
    out["recording_mb"] = _nbytes(rec)
    import gc

    gc.collect()
    out["rss_after_sim_mb"] = _status_mb("VmRSS")

    def timed_ekf():
        c0 = time.process_time()
        est = run_ekf(rec)
        out["ekf_cpu_seconds"] = time.process_time() - c0
        return est

    ekf, out["ekf_seconds"], out["ekf_peak_mb"] = _phase(timed_ekf)
    out["ekf_pos_mm"] = _pos_rms_mm(ekf, rec)
    out["ekf_result_mb"] = _nbytes(ekf)
    if estimator == "smoother":
        from fgtrack.smoother import run_smoother

        est, out["smoother_seconds"], out["smoother_peak_mb"] = _phase(lambda: run_smoother(rec, initial=ekf))
        out["smoother_pos_mm"] = _pos_rms_mm(est, rec)
        out["smoother_result_mb"] = _nbytes(est)
        out["windows"] = int(est.attrs.get("windows", 1))
        out["converged"] = bool(est.attrs.get("converged", True))
    out["process_peak_mb"] = _maxrss_mb()
    return out


# --------------------------------------------------------------------------- parent

def run_child(estimator: str, minutes: float, condition: int, seed: int) -> dict:
    """Run :func:`child` in a fresh interpreter; its dict, or one with ``error`` set."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", estimator, "--minutes", repr(minutes),
           "--condition", str(condition), "--seed", str(seed)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    for line in p.stdout.splitlines():
        if line.startswith(_MARK):
            return json.loads(line[len(_MARK):])
    tail = (p.stderr.strip().splitlines() or ["(no output)"])[-8:]
    return {"estimator": estimator, "minutes": minutes, "error": f"exit code {p.returncode} after "
            f"{time.perf_counter() - t0:.0f} s: " + " | ".join(tail)}


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def print_table(results: list[dict]) -> None:
    """One row per timed estimator run (the smoother runs' EKF phase gets its own row)."""
    rows = []
    for r in results:
        if "error" in r:
            rows.append((r["estimator"], r["minutes"], None, None, None, None, None, None, None, r["error"]))
            continue
        if r["estimator"] == "ekf":
            rows.append(("ekf", r["minutes"], r["ekf_seconds"], r["process_peak_mb"], r["ekf_peak_mb"],
                         r["sim_peak_mb"], r.get("ekf_result_mb"), r["ekf_pos_mm"], None, ""))
        else:
            rows.append(("ekf (smoother's guess)", r["minutes"], r["ekf_seconds"], None, r["ekf_peak_mb"],
                         r["sim_peak_mb"], r.get("ekf_result_mb"), r["ekf_pos_mm"], None, ""))
            note = f"{r['windows']} windows" + ("" if r["converged"] else ", not all converged")
            rows.append(("smoother", r["minutes"], r["smoother_seconds"], r["process_peak_mb"],
                         r["smoother_peak_mb"], r["sim_peak_mb"], r.get("smoother_result_mb"), r["smoother_pos_mm"],
                         r["windows"], note))
    shortest = {}
    for name, minutes, sec, *_ in rows:
        if sec is not None and (name not in shortest or minutes < shortest[name][0]):
            shortest[name] = (minutes, sec / minutes)
    print()
    print(f"{'estimator':<22} {'min':>5} {'samples':>8} {'wall [s]':>9} {'s / min':>8} {'ratio':>6} "
          f"{'peak RSS':>9} {'phase peak':>10} {'sim peak':>9} {'result':>7} {'pos RMS':>8}  notes")
    print(f"{'':<22} {'':>5} {'':>8} {'':>9} {'':>8} {'':>6} {'[MB]':>9} {'[MB]':>10} {'[MB]':>9} {'[MB]':>7} "
          f"{'[mm]':>8}")
    samples = {(r["estimator"], r["minutes"]): r.get("samples") for r in results}
    for name, minutes, sec, peak, phase, sim, size, pos, _, note in rows:
        per_min = None if sec is None else sec / minutes
        ratio = None if per_min is None else per_min / shortest[name][1]
        est = "smoother" if name.startswith("ekf (") or name == "smoother" else "ekf"
        print(f"{name:<22} {minutes:>5g} {_f(samples.get((est, minutes)), 'd'):>8} {_f(sec, '.2f'):>9} "
              f"{_f(per_min, '.3f'):>8} {_f(ratio, '.2f'):>6} {_f(peak, '.0f'):>9} {_f(phase, '.0f'):>10} "
              f"{_f(sim, '.0f'):>9} {_f(size, '.0f'):>7} {_f(pos, '.1f'):>8}  {note}")
    print(f"\nratio: time per minute / the shortest run's (about 1 = linear cost). peak RSS: "
          f"getrusage ru_maxrss of the whole run's process (simulation included). phase peak: the "
          f"estimator phase alone (VmHWM reset after the simulation; includes the recording in memory). "
          f"sim peak: ru_maxrss right after simulate(). result: the numpy arrays of the returned Estimate "
          f"(one row per sample: linear in length by design). pos RMS: |p_tb - reference| after {SKIP_S:g} s.")
    sims = {}
    for r in results:  # the first run of each length (every run simulates the same trial)
        if "error" not in r:
            sims.setdefault(r["minutes"], (r["sim_peak_mb"], r["rss_after_sim_mb"], r["rss_after_import_mb"],
                                           r.get("recording_mb"), r["sim_seconds"]))
    if sims:
        print("simulation (peak RSS after simulate() / RSS held after it / RSS after the imports / the "
              "Recording's arrays, wall time): "
              + "; ".join(f"{m:g} min: {p:.0f} / {a:.0f} / {i:.0f} / {_f(rb, '.0f')} MB, {s:.2f} s"
                          for m, (p, a, i, rb, s) in sorted(sims.items())))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0, 30.0],
                    help="recording lengths in minutes (default: 1 5 30)")
    ap.add_argument("--estimators", nargs="+", choices=("ekf", "smoother"), default=["ekf", "smoother"])
    ap.add_argument("--condition", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--child", choices=("ekf", "smoother"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        out = child(args.child, args.minutes[0], args.condition, args.seed)
        print(_MARK + json.dumps(out), flush=True)
        return 0
    minutes = sorted(args.minutes)
    order = [e for e in ("ekf", "smoother") if e in args.estimators]  # smoother last, longest last
    results = []
    for est in order:
        for m in minutes:
            r = run_child(est, m, args.condition, args.seed)
            results.append(r)
            if "error" in r:
                print(f"{est} {m:g} min: FAILED {r['error']}", flush=True)
            else:
                sec = r["smoother_seconds"] if est == "smoother" else r["ekf_seconds"]
                cpu = f" (EKF CPU {r['ekf_cpu_seconds']:.1f} s)" if est == "ekf" else ""
                print(f"{est} {m:g} min: {sec:.1f} s{cpu}, peak {r['process_peak_mb']:.0f} MB "
                      f"(simulation {r['sim_seconds']:.1f} s, {r['sim_peak_mb']:.0f} MB)", flush=True)
    print_table(results)
    return 0 if all("error" not in r for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
