"""What the smoother's self-calibration recovers, and what the data can tell it.

For each condition and seed: the smoother with the recorded (measured) setup
(``file``), with the simulator's true setup substituted (``true``; the
/setup/sigma priors kept), or with the true setup and the readings corrected by
the true residual maps, ``y <- A_l^-1 y`` (``truemaps``: every calibration
error removed), for a ``calibrate`` mode. Prints, per run, the position RMS,
the constant part of the position error (mean error vector, frame b) and what
is left around it, the calibration estimates against the truth (moment scale,
magnet offset p^t_m, magnetometer positions, residual maps) and, with
``--posterior``, the posterior 1-sigma of the calibration variables and of
p_tb at the middle sample (linearised at the solution, QR, robust weights at
the solution). ``--summary`` turns the ``--json`` rows into mean +- std tables.

    PYTHONPATH=. nice -n 19 python experiments/calibration_observability.py \
        --conditions 2 --seeds 0 1 2 3 4 --posterior --json c2.jsonl \
        --variants file:full true:none true:full truemaps:none truemaps:full file:none file:geometry
    PYTHONPATH=. python experiments/calibration_observability.py --summary c2.jsonl

``--sim magnetometer.gradient_uT_per_m=0`` (simulator options), ``--set
huber_k=0`` (smoother options), ``--noise ...`` and ``--sigma ...`` (priors)
vary one thing at a time. The recordings and EKF runs are cached in
``--cache`` (default /tmp/fgtrack-calobs).

Findings (2026-12, 70 s trials, seeds 0-4, 4 magnetometers): condition 2 is
limited by the information in the data, not by the solver. The trunk turns
about its (near vertical) long axis, so in frame b the vertical earth field
and the magnet's field are both constant: the residual maps' action on the
vertical field is indistinguishable from a few millimetres of magnet position,
and the relative heading about the moment axis (also near vertical) trades
against the lateral lever arm in the IMU chains. Posterior 1-sigma of p_tb
about (3.7, 5.2, 2.3) mm; the maps' uncertainty is what makes it (with them
known: about 1.7 mm). With every calibration error removed the smoother is at
0.8 mm.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import time

import gtsam
import numpy as np

import fgtrack.smoother.batch as batch_mod
from factors import keys
from factors.relative import relative_pose
from fgtrack.ekf import run_ekf
from fgtrack.evaluation import evaluate
from fgtrack.rotations import quat_to_rot
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.smoother import SmootherOptions, run_smoother
from fgtrack.smoother.lm import linearize


def simulation_options(condition: int, seed: int, duration: float, overrides=()) -> SimulationOptions:
    """The trial's options; ``overrides`` like ``magnetometer.field_model=dipole`` (value parsed as its type)."""
    opts = SimulationOptions(condition=condition, seed=seed, duration=duration)
    for kv in overrides:
        path, value = kv.split("=")
        group, name = path.split(".")
        sub = getattr(opts, group)
        old = getattr(sub, name)
        new = value if isinstance(old, str) else (value.lower() in ("1", "true") if isinstance(old, bool)
                                                  else float(value))
        setattr(opts, group, dataclasses.replace(sub, **{name: new}))
    return opts


def load(condition: int, seed: int, duration: float, cache: str, overrides=()):
    os.makedirs(cache, exist_ok=True)
    tag = "".join(f"_{kv}" for kv in overrides)
    path = os.path.join(cache, f"c{condition}_s{seed}_d{duration:g}{tag}.pkl")
    if os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    rec = simulate(simulation_options(condition, seed, duration, overrides))
    ekf = run_ekf(rec)
    with open(path, "wb") as f:
        pickle.dump((rec, ekf), f)
    return rec, ekf


def with_true_setup(rec):
    """The recording with /setup replaced by /reference/setup (the file's sigmas kept)."""
    true = dataclasses.replace(rec.reference.setup, sigma=dict(rec.setup.sigma))
    return dataclasses.replace(rec, setup=true)


def with_true_maps(rec):
    """:func:`with_true_setup` and the readings corrected by the true residual maps: y <- A_l^-1 y."""
    A_inv = np.linalg.inv(rec.reference.extra["mag_calibration"])
    return dataclasses.replace(with_true_setup(rec), mag=np.einsum("lij,nlj->nli", A_inv, rec.mag))


class Capture:
    """Keeps the last problem and solution of ``smooth_stretch`` (for the posterior)."""

    def __init__(self):
        self.problem = self.values = None
        self._build, self._read = batch_mod.build_problem, batch_mod.read_params

    def __enter__(self):
        def build(*a, **k):
            self.problem = self._build(*a, **k)
            return self.problem

        def read(values, setup, layout):
            self.values = values
            return self._read(values, setup, layout)

        batch_mod.build_problem, batch_mod.read_params = build, read
        return self

    def __exit__(self, *exc):
        batch_mod.build_problem, batch_mod.read_params = self._build, self._read


def posterior(problem, values, k_mid: int) -> dict:
    """Posterior 1-sigma of the calibration variables and of p_tb at sample k_mid.

    Also ``p_tb|<group>``: p_tb's 1-sigma were that group of calibration
    variables known exactly (Schur complement of the joint marginal), which
    names the parameters p_tb's uncertainty comes from.
    """
    gfg = linearize(problem.rest, values, problem.batches)
    tree = gfg.eliminateMultifrontal(problem.ordering, gtsam.EliminateQR)
    L = problem.batches[0].params.n_mag
    groups = {"scale": [keys.MOMENT_SCALE], "magnet": [keys.MAGNET_OFFSET],
              "pos": [keys.mag_position(l) for l in range(L)], "maps": [keys.mag_calibration(l) for l in range(L)]}
    groups = {g: [k for k in ks if values.exists(k)] for g, ks in groups.items()}
    groups = {g: ks for g, ks in groups.items() if ks}
    kx, kh = keys.trunk_pose(k_mid), keys.hand_pose(k_mid)
    order = [kx, kh] + [k for ks in groups.values() for k in ks]
    joint = tree.jointMarginalCovariance(order)
    C = np.block([[joint.at(a, b) for b in order] for a in order])
    dims = [joint.at(k, k).shape[0] for k in order]
    start = dict(zip(order, np.cumsum([0] + dims[:-1])))
    idx = lambda ks: np.concatenate([np.arange(start[k], start[k] + joint.at(k, k).shape[0]) for k in ks])
    rel = relative_pose(values.atPose3(kx), values.atPose3(kh), jacobians=True)
    J = np.zeros((3, C.shape[0]))
    J[:, idx([kx])], J[:, idx([kh])] = rel.dp_trunk, rel.dp_hand
    C_p = J @ C @ J.T
    out = {"p_tb": np.sqrt(np.diag(C_p))}
    for name, key in (("scale", keys.MOMENT_SCALE), ("magnet", keys.MAGNET_OFFSET)):
        if values.exists(key):
            out[name] = np.sqrt(np.diag(joint.at(key, key)))
    for l in range(L):
        if values.exists(keys.mag_position(l)):
            out[f"pos{l}"] = np.sqrt(np.diag(joint.at(keys.mag_position(l), keys.mag_position(l))))
    for g, ks in groups.items():
        i = idx(ks)
        C_pg = J @ C[:, i]
        out[f"p_tb|{g}"] = np.sqrt(np.maximum(np.diag(C_p - C_pg @ np.linalg.solve(C[np.ix_(i, i)], C_pg.T)), 0))
    return out


def calibration_errors(rec, est, used_setup, maps_corrected: bool = False) -> dict:
    """Calibration estimates minus the truth (mm, %)."""
    true = rec.reference.setup
    e = est.extra
    scale_true = np.linalg.norm(true.magnet_moment) / np.linalg.norm(used_setup.magnet_moment)
    d_pos = (e["calibration/mag_position"] - true.mag_position) * 1e3
    A_true = np.eye(3) if maps_corrected else np.asarray(rec.reference.extra["mag_calibration"])
    # Data: A R_bl,true^T (...); model: A_est R_bl,used^T (...)  =>  A_est should be A R_bl,true^T R_bl,used.
    A_eff = A_true @ np.swapaxes(quat_to_rot(true.mag_orientation), -1, -2) @ quat_to_rot(used_setup.mag_orientation)
    return {
        "scale_err_pct": 100 * (float(e["calibration/moment_scale"]) / scale_true - 1),
        "magnet_err_mm": (e["calibration/magnet_position"] - true.magnet_position) * 1e3,
        "magnet_prior_err_mm": (used_setup.magnet_position - true.magnet_position) * 1e3,
        "mag_pos_err_mm": d_pos,
        "mag_pos_common_mm": d_pos.mean(axis=0),
        "map_err_max": float(np.max(np.abs(e["calibration/mag_gain"] - A_eff))),
    }


def run(condition, seed, variant, args):
    rec, ekf = load(condition, seed, args.duration, args.cache, args.sim or ())
    which, mode = variant.split(":")
    r = {"file": lambda x: x, "true": with_true_setup, "truemaps": with_true_maps}[which](rec)
    if args.sigma:
        sig = dict(r.setup.sigma, **{k: float(v) for k, v in (kv.split("=") for kv in args.sigma)})
        r = dataclasses.replace(r, setup=dataclasses.replace(r.setup, sigma=sig))
    opts = SmootherOptions(calibrate=mode)
    if args.noise:
        opts.noise = dataclasses.replace(opts.noise, **{k: float(v) for k, v in (kv.split("=") for kv in args.noise)})
    for kv in args.set or []:
        name, value = kv.split("=")
        setattr(opts, name, type(getattr(opts, name))(value) if getattr(opts, name) is not None else float(value))
    t0 = time.perf_counter()
    with Capture() as cap:
        est = run_smoother(r, opts, initial=ekf)
    seconds = time.perf_counter() - t0
    ev = evaluate(rec, est, skip=args.skip)
    ev_ekf = evaluate(rec, ekf, skip=args.skip)
    ref_t = rec.reference.time
    keep = ref_t >= ref_t[0] + args.skip
    err = (est.p_tb - rec.reference.p_tb)[keep] * 1e3
    mean = err.mean(axis=0)
    label = variant + "".join(f" {kv}" for group in (args.sim, args.set, args.noise, args.sigma) for kv in group or ())
    row = dict(condition=condition, seed=seed, variant=label, seconds=seconds,
               pos_rms_mm=ev.pos_rms_mm, ekf_pos_rms_mm=ev_ekf.pos_rms_mm, rel_rms_deg=ev.rel_rms_deg,
               offset_mm=mean, offset_norm_mm=float(np.linalg.norm(mean)),
               residual_rms_mm=float(np.sqrt(np.mean(np.sum((err - mean) ** 2, axis=1)))),
               **calibration_errors(rec, est, r.setup, which == "truemaps"))
    if args.posterior:
        row["posterior"] = posterior(cap.problem, cap.values, rec.n // 2)
    return row


def fmt(x):
    return np.array2string(np.asarray(x), precision=2, suppress_small=True, separator=" ")


def summarize(paths) -> None:
    """Mean +- std over seeds of each (condition, variant) in JSON-lines files written with --json."""
    rows = [json.loads(line) for p in paths for line in open(p) if line.strip()]
    groups = {}
    for r in rows:
        groups.setdefault((r["condition"], r["variant"]), {})[r["seed"]] = r  # last run of a seed wins
    ms = lambda x: f"{np.mean(x):.2f} ± {np.std(x, ddof=1) if len(x) > 1 else 0:.2f}"
    print("| cond | setup:calibrate | trials | pos RMS [mm] | EKF [mm] | abs(offset) [mm] | rest RMS [mm] | "
          "abs(scale err) [%] | abs(magnet err) [mm] | abs(magnet prior err) [mm] | post. sigma p_tb [mm] |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for (c, v), by_seed in sorted(groups.items()):
        g = list(by_seed.values())
        get = lambda k: [r[k] for r in g]
        norm = lambda k: [float(np.linalg.norm(r[k])) for r in g]
        post = [r["posterior"]["p_tb"] for r in g if "posterior" in r]
        post_s = fmt(np.sqrt(np.mean(np.square(post), axis=0)) * 1e3) if post else ""
        print(f"| {c} | {v} | {len(g)} | {ms(get('pos_rms_mm'))} | {ms(get('ekf_pos_rms_mm'))} | "
              f"{ms(get('offset_norm_mm'))} | {ms(get('residual_rms_mm'))} | "
              f"{ms(np.abs(get('scale_err_pct')))} | {ms(norm('magnet_err_mm'))} | {ms(norm('magnet_prior_err_mm'))} | "
              f"{post_s} |")
    print()
    print("| cond | setup:calibrate | scale err within 1 % | magnet err within 1 mm | post. sigma scale [%] "
          "(prior) | post. sigma magnet [mm] (prior) | magnet moved [mm] |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for (c, v), by_seed in sorted(groups.items()):
        g = [r for r in by_seed.values() if "scale" in r.get("posterior", {})]
        if not g:
            continue
        ok_s = sum(abs(r["scale_err_pct"]) <= 1.0 for r in g)
        ok_m = sum(np.linalg.norm(r["magnet_err_mm"]) <= 1.0 for r in g)
        ps = np.mean([r["posterior"]["scale"][0] for r in g]) * 100
        pm = np.sqrt(np.mean(np.square([r["posterior"]["magnet"] for r in g]), axis=0)) * 1e3
        moved = [float(np.linalg.norm(np.subtract(r["magnet_err_mm"], r["magnet_prior_err_mm"]))) for r in g]
        print(f"| {c} | {v} | {ok_s}/{len(g)} | {ok_m}/{len(g)} | {ps:.2f} (3.00) | {fmt(pm)} (1.5 each) | "
              f"{ms(moved)} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", type=int, nargs="+", default=[2])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--variants", nargs="+", default=["file:none", "file:full", "true:none", "true:full"])
    ap.add_argument("--duration", type=float, default=70.0)
    ap.add_argument("--skip", type=float, default=10.0)
    ap.add_argument("--posterior", action="store_true")
    ap.add_argument("--set", nargs="*", help="SmootherOptions overrides, name=value")
    ap.add_argument("--sim", nargs="*", help="SimulationOptions overrides, group.name=value")
    ap.add_argument("--noise", nargs="*", help="NoiseParameters overrides, name=value")
    ap.add_argument("--sigma", nargs="*", help="/setup/sigma overrides, key=value")
    ap.add_argument("--cache", default="/tmp/fgtrack-calobs")
    ap.add_argument("--json", help="append rows to this JSON-lines file")
    ap.add_argument("--summary", nargs="+", help="only summarise these JSON-lines files")
    args = ap.parse_args()
    if args.summary:
        summarize(args.summary)
        return
    print("| cond | seed | setup:calibrate | pos RMS | EKF | offset (b) [mm] | |offset| | rest RMS | "
          "scale err % | magnet err [mm] | prior err [mm] | mag-pos common [mm] | map err | s |")
    print("|---|---|---|---:|---:|---|---:|---:|---:|---|---|---|---:|---:|")
    for c in args.conditions:
        for variant in args.variants:
            for s in args.seeds:
                row = run(c, s, variant, args)
                print(f"| {c} | {s} | {variant} | {row['pos_rms_mm']:.2f} | {row['ekf_pos_rms_mm']:.2f} | "
                      f"{fmt(row['offset_mm'])} | {row['offset_norm_mm']:.2f} | {row['residual_rms_mm']:.2f} | "
                      f"{row['scale_err_pct']:.2f} | {fmt(row['magnet_err_mm'])} | {fmt(row['magnet_prior_err_mm'])} | "
                      f"{fmt(row['mag_pos_common_mm'])} | {row['map_err_max']:.4f} | {row['seconds']:.0f} |",
                      flush=True)
                if "posterior" in row:
                    print("    posterior sigma: " + ", ".join(
                        f"{k} {fmt(v * (100 if k == 'scale' else 1e3))}" for k, v in row["posterior"].items()),
                          flush=True)
                if args.json:
                    with open(args.json, "a") as f:
                        f.write(json.dumps(row, default=lambda o: np.asarray(o).tolist()) + "\n")


if __name__ == "__main__":
    main()
