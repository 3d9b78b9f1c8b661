"""The orientation EKF and smoother against VQF on the real BROAD trials: accuracy and time, side by side.

    python experiments/broad.py [DIR] [--out docs] [--figure-trial 30] [--trials 02,30]

DIR holds BROAD trial files (``*.hdf5``) and ``trials.json`` (default
``../shared/data/broad`` relative to the repository root). Every trial runs,
in the same process and one after the other, through

- ``ekf``: :func:`fgtrack.orientation.run_orientation_ekf` (causal),
- ``smoother``: :func:`fgtrack.orientation.run_orientation_smoother` (offline,
  started from that EKF estimate; its time excludes the EKF's),
- ``vqf``: VQF in real time, 9D (``vqf.VQF(Ts).updateBatch``, default parameters),
- ``vqf_offline``: offline VQF, 9D (``vqf.offlineVQF``, default parameters),

VQF from the ``vqf`` package (``pip install -e '.[broad]'``). Metrics are the
BROAD paper's (:func:`fgtrack.evaluation.orientation_errors_deg`): the error
quaternion ``q_est q_opt^-1`` in the global frame, its total angle, heading
and inclination parts, RMS in degrees over the samples with ``movement``
true and a finite optical reference, no heading offset removed, averaged over
trials. fgtrack's estimates are in frame g (x magnetic north, y west, z up),
VQF's and the optical reference in ENU; both are taken to frame g by the same
fixed turn about the vertical (:data:`fgtrack.broad.Q_G_ENU`), which leaves
every one of the three errors unchanged.

Writes ``OUT/broad-table.md`` and ``OUT/broad-table.csv`` and the figure
``OUT/figures/broad-error-<trial>.png`` (error over time of the four methods on
one disturbed trial). One set of parameters for all trials: the documented
defaults of :class:`fgtrack.orientation.OrientationOptions`.

Data: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A Benchmark for
Robust Inertial Orientation Estimation", Data 6(7):72, 2021,
doi:10.3390/data6070072 (CC BY 4.0).
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from fgtrack.broad import Q_G_ENU, SOURCE, read_broad  # noqa: E402
from fgtrack.evaluation import orientation_errors_deg  # noqa: E402
from fgtrack.orientation import run_orientation_ekf, run_orientation_smoother  # noqa: E402
from fgtrack.rotations import quat_mul  # noqa: E402

METHODS = ("ekf", "smoother", "vqf", "vqf_offline")
LABELS = {"ekf": "fgtrack EKF", "smoother": "fgtrack smoother", "vqf": "VQF real-time 9D",
          "vqf_offline": "VQF offline 9D"}
#: Table groups: (title, the trials.json group name).
GROUPS = (("undisturbed", "undisturbed"), ("tapping", "tapping"), ("vibration", "vibration"),
          ("magnet in the room", "stationary_magnet"), ("magnet on the board", "attached_magnet"))


def run_trial(path: str) -> dict:
    """All four methods on one trial: per method the error series, RMS and seconds."""
    import vqf

    rec = read_broad(path)
    ref = rec.reference
    valid = ref.valid & np.all(np.isfinite(ref.q_gb), axis=1)
    Ts = 1.0 / (1.0 / float(np.median(np.diff(rec.time))))
    gyr = np.ascontiguousarray(rec.base_gyr)
    acc = np.ascontiguousarray(rec.base_acc)
    mag = np.ascontiguousarray(rec.mag[:, 0])
    out = {"trial": rec.attrs.get("trial", os.path.basename(path)), "n": rec.n,
           "duration": float(rec.time[-1] - rec.time[0]), "q": {}, "seconds": {}}

    out["cpu"] = {}

    def timed(name, f):
        t0, c0 = time.perf_counter(), time.process_time()
        value = f()
        out["seconds"][name] = time.perf_counter() - t0
        out["cpu"][name] = time.process_time() - c0
        return value

    ekf = timed("ekf", lambda: run_orientation_ekf(rec))
    smoother = timed("smoother", lambda: run_orientation_smoother(rec, initial=ekf))
    online = timed("vqf", lambda: vqf.VQF(Ts).updateBatch(gyr, acc, mag)["quat9D"])
    offline = timed("vqf_offline", lambda: vqf.offlineVQF(gyr, acc, mag, Ts)["quat9D"])

    out["q"] = {"ekf": ekf.q_gb, "smoother": smoother.q_gb,
                "vqf": quat_mul(Q_G_ENU, online), "vqf_offline": quat_mul(Q_G_ENU, offline)}
    out["errors"], out["rms"] = {}, {}
    for m in METHODS:
        total, heading, incl = orientation_errors_deg(out["q"][m], ref.q_gb)
        out["errors"][m] = (total, heading, incl)
        out["rms"][m] = tuple(float(np.sqrt(np.mean(e[valid] ** 2))) for e in (total, heading, incl))
    out["time"], out["valid"] = rec.time, valid
    out["smoother_iterations"] = int(smoother.attrs["iterations"])
    return out


def warm_up(path: str) -> float:
    """Run both estimators once on the first 20 s of a trial so that numba's compilation is not timed."""
    import dataclasses

    t0 = time.perf_counter()
    rec = read_broad(path)
    n = min(rec.n, int(20.0 / float(np.median(np.diff(rec.time)))))
    short = dataclasses.replace(rec, time=rec.time[:n], base_acc=rec.base_acc[:n], base_gyr=rec.base_gyr[:n],
                                mag=rec.mag[:n], reference=None)
    run_orientation_smoother(short, initial=run_orientation_ekf(short))
    return time.perf_counter() - t0


def trial_groups(trials_json: str) -> dict:
    with open(trials_json) as f:
        data = json.load(f)
    return {name: set(t["groups"]) for name, t in data["trials"].items()}


def markdown(results: list, groups: dict, command: str, figure_name: str | None) -> str:
    lines = ["# Trunk orientation on the real BROAD trials: fgtrack's EKF and smoother against VQF", "",
             "Generated by `experiments/broad.py`; regenerate with", "", f"    {command}", "",
             f"Data: {SOURCE}. {len(results)} trials; BROAD metrics: RMS in degrees over the samples with "
             "`movement` true and a finite optical reference, error `q_est q_opt^-1` in the global frame, "
             "no heading offset removed. One parameter set for all trials (the documented defaults). "
             "VQF: the `vqf` package, default parameters, 9D.", ""]
    means = {m: np.mean([r["rms"][m] for r in results], axis=0) for m in METHODS}
    lines += ["## Mean over the trials", "", "| method | total | heading | inclination |", "|---|---|---|---|"]
    for m in METHODS:
        lines.append(f"| {LABELS[m]} | {means[m][0]:.2f} | {means[m][1]:.2f} | {means[m][2]:.2f} |")
    lines += ["", "## Per trial: total RMS (heading / inclination) [deg]", "",
              "| trial | " + " | ".join(LABELS[m] for m in METHODS) + " |", "|---|" + "---|" * len(METHODS)]
    for r in results:
        cells = [f"{r['rms'][m][0]:.2f} ({r['rms'][m][1]:.2f} / {r['rms'][m][2]:.2f})" for m in METHODS]
        lines.append(f"| {r['trial']} | " + " | ".join(cells) + " |")
    lines += ["", "## Per group: mean total RMS (heading / inclination) [deg]", "",
              "| group | trials | " + " | ".join(LABELS[m] for m in METHODS) + " |",
              "|---|---|" + "---|" * len(METHODS)]
    for title, key in GROUPS:
        members = [r for r in results if key in groups.get(r["trial"], ())]
        if not members:
            continue
        cells = []
        for m in METHODS:
            v = np.mean([r["rms"][m] for r in members], axis=0)
            cells.append(f"{v[0]:.2f} ({v[1]:.2f} / {v[2]:.2f})")
        lines.append(f"| {title} | {len(members)} | " + " | ".join(cells) + " |")
    if figure_name:
        lines += ["", f"![error over time](figures/{figure_name})", "",
                  "Total and heading error over time of the four methods on one disturbed trial (movement phases)."]
    attached = [r for r in results if "attached_magnet" in groups.get(r["trial"], ())]
    lines += ["", "## Time per trial (this machine, one process, methods one after the other)", "",
              "| method | wall mean [s] | wall max [s] | CPU mean [s] | CPU max [s] | trial duration / mean wall |",
              "|---|---|---|---|---|---|"]
    mean_duration = np.mean([r["duration"] for r in results])
    for m in METHODS:
        s = np.array([r["seconds"][m] for r in results])
        c = np.array([r["cpu"][m] for r in results])
        lines.append(f"| {LABELS[m]} | {s.mean():.2f} | {s.max():.2f} | {c.mean():.2f} | {c.max():.2f} | "
                     f"{mean_duration / s.mean():.0f}x |")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines += ["", "The smoother's time excludes the EKF run that initialises it; numba's compilation "
              "(cached on disk) is done by an untimed warm-up run before the first trial. CPU is this process's time (wall time grows with "
              f"other jobs on the machine). Mean trial duration {mean_duration:.0f} s; "
              f"{platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at the end of the run.",
              "", "## Against the baselines", ""]
    side = lambda a, b: "lower" if a <= b else "higher"  # noqa: E731
    lines.append(f"- EKF mean total {means['ekf'][0]:.2f}, VQF real-time {means['vqf'][0]:.2f}: "
                 + side(means["ekf"][0], means["vqf"][0]))
    lines.append(f"- smoother mean total {means['smoother'][0]:.2f}, offline VQF {means['vqf_offline'][0]:.2f}: "
                 + side(means["smoother"][0], means["vqf_offline"][0]))
    for r in attached:
        v, w = r["rms"]["smoother"][0], r["rms"]["vqf_offline"][0]
        lines.append(f"- {r['trial']} (magnet on the board): smoother {v:.2f}, offline VQF {w:.2f}, "
                     f"EKF {r['rms']['ekf'][0]:.2f}")
    return "\n".join(lines) + "\n"


def write_csv(path: str, results: list, groups: dict) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "groups", "method", "total_rms_deg", "heading_rms_deg", "inclination_rms_deg",
                    "wall_s", "cpu_s", "duration_s"])
        for r in results:
            g = ";".join(sorted(groups.get(r["trial"], ())))
            for m in METHODS:
                w.writerow([r["trial"], g, m] + [f"{x:.4f}" for x in r["rms"][m]]
                           + [f"{r['seconds'][m]:.3f}", f"{r['cpu'][m]:.3f}", f"{r['duration']:.1f}"])


def figure(path: str, r: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    t = r["time"] - r["time"][0]
    for m in METHODS:
        total, heading, _ = r["errors"][m]
        for ax, e in zip(axes, (total, heading)):
            ax.plot(t, np.where(r["valid"], e, np.nan), lw=0.8, label=f"{LABELS[m]} ({r['rms'][m][0]:.2f} deg)")
    axes[0].set_ylabel("total error [deg]")
    axes[1].set_ylabel("heading error [deg]")
    axes[1].set_xlabel("time [s] (movement phases only)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"BROAD {r['trial']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("dir", nargs="?", default=os.path.join(ROOT, "..", "shared", "data", "broad"),
                        help="directory of BROAD .hdf5 trials and trials.json")
    parser.add_argument("--out", default=os.path.join(ROOT, "docs"), help="directory for the table and figure")
    parser.add_argument("--trials", help="comma-separated trial number prefixes (default: all)")
    parser.add_argument("--figure-trial", default="30", help="trial number prefix of the figure (default 30)")
    args = parser.parse_args(argv)
    paths = sorted(glob.glob(os.path.join(args.dir, "*.hdf5")))
    if args.trials:
        keep = tuple(p.strip() for p in args.trials.split(","))
        paths = [p for p in paths if os.path.basename(p).startswith(keep)]
    if not paths:
        print(f"{args.dir}: no BROAD .hdf5 trials", file=sys.stderr)
        return 2
    groups = trial_groups(os.path.join(args.dir, "trials.json"))
    warmup = warm_up(paths[0])
    print(f"numba compilation and first calls (untimed warm-up): {warmup:.1f} s", flush=True)
    results, figure_name = [], None
    for p in paths:
        r = run_trial(p)
        print(f"{r['trial']}: " + "  ".join(f"{m} {r['rms'][m][0]:.2f} deg {r['seconds'][m]:.1f} s" for m in METHODS),
              flush=True)
        if os.path.basename(p).startswith(args.figure_trial):
            os.makedirs(os.path.join(args.out, "figures"), exist_ok=True)
            figure_name = f"broad-error-{args.figure_trial}.png"
            figure(os.path.join(args.out, "figures", figure_name), r)
        for key in ("q", "errors", "time", "valid"):
            if not os.path.basename(p).startswith(args.figure_trial):
                r.pop(key)
        results.append(r)
    os.makedirs(args.out, exist_ok=True)
    command = "python experiments/broad.py" + ("" if args.trials is None else f" --trials {args.trials}")
    text = markdown(results, groups, command, figure_name)
    with open(os.path.join(args.out, "broad-table.md"), "w") as f:
        f.write(text)
    write_csv(os.path.join(args.out, "broad-table.csv"), results, groups)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
