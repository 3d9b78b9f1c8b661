"""Both estimators on imported recordings: the CSV round trip, and condition 2 with a calibration's prior.

Part ``roundtrip``: a simulated trial (240 Hz, IMU noise densities halved so that every
4th sample has the simulator's usual 60 Hz noise) is written as a lab's exports (Xsens
files for both IMUs at 60 Hz, the board at 80 Hz on its own clock 1.3 s behind, raw
counts; `fgtrack.simulation.exports`), imported with the board's clock estimated (given in condition 1, where the trunk hardly turns),
and filtered and smoothed; so is the same trial taken directly (every 4th sample).
Prints the position RMS of each and their ratio (imported / original), the estimated
board clock's error, and two controls: the ratio for the original with only its board
readings rounded to counts (a change of the data far below the noise), and for the
original with its board's noise drawn afresh (same truth, same 1-sigma): how much the
estimators' error on one trial moves with the noise realization alone, the spread within
which an import that adds nothing cannot be told from the original.

Part ``calibration``: a condition-2 trial whose magnetometers are uncalibrated (5 %
scale, 3 deg misalignment, 10 uT offsets), a one-minute calibration trial of the same
board (`fgtrack.simulation.calibration_motion`), `calibrate_recording`, then the import
applying it (``/setup/sigma/mag_map``, q_bl from the calibration). Prints the EKF's and
the smoother's position RMS and their ratio; the smoother's with the calibration taken as
exact (maps held at identity); what condition 2 cannot observe: the setup file's magnet
offset error |p^t_m true - file| and the smoother's posterior 1-sigma of that offset
(its prior: ``sigma/magnet_position``); and both estimators on the same recording with
the setup's geometry (moment, magnet offset, magnetometer positions) replaced by the
truth, priors unchanged.

Usage: ``python experiments/import_round_trip.py [--part roundtrip calibration] [--seeds 0 1] [--duration 70]
[--conditions 1 2 3] [--gradient UT_PER_M]``
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile

import numpy as np

from fgtrack.csv_import import import_csv
from fgtrack.ekf import run_ekf
from fgtrack.evaluation import evaluate
from fgtrack.mag_calibration import calibrate_recording, write_calibration
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.calibration_motion import CalibrationTrialOptions, lab_raw_readings, simulate_calibration_trial
from fgtrack.simulation.calibration_motion import soft_iron_map
from fgtrack.simulation.exports import HMC_UT_PER_COUNT, write_trial_exports
from fgtrack.simulation.sensors import ImuErrorOptions, MagnetometerErrorOptions
from fgtrack.smoother import SmootherOptions, run_smoother
from fgtrack.types import Extra, Recording, Reference, setup_sigma

SKIP_S = 10.0
FINE, EVERY_BASE, EVERY_BOARD = 240.0, 4, 3
BOARD_OFFSET = 1.3


def _imu_at_60hz() -> ImuErrorOptions:
    d = ImuErrorOptions()
    k = np.sqrt(FINE / 60.0)
    return dataclasses.replace(d, gyr_noise_density=d.gyr_noise_density / k, acc_noise_density=d.acc_noise_density / k)


def every(rec: Recording, k: int) -> Recording:
    s = slice(None, None, k)
    r = rec.reference
    ref = Reference(time=r.time[s], p_tb=r.p_tb[s], q_bt=r.q_bt[s], q_gb=r.q_gb[s], setup=r.setup,
                    extra={key: v[s] if np.ndim(v) and np.shape(v)[0] == rec.n else v for key, v in r.extra.items()})
    return Recording(time=rec.time[s], base_acc=rec.base_acc[s], base_gyr=rec.base_gyr[s],
                     target_acc=rec.target_acc[s], target_gyr=rec.target_gyr[s], mag=rec.mag[s],
                     setup=rec.setup, reference=ref, attrs=rec.attrs)


def with_reference(imported: Recording, original: Recording) -> Recording:
    """The imported recording with the original's truth on the imported clock (the base IMU's)."""
    shift = imported.time[0] - original.time[0]
    r = original.reference
    imported.reference = Reference(time=r.time + shift, p_tb=r.p_tb, q_bt=r.q_bt, q_gb=r.q_gb, setup=r.setup)
    return imported


def errors(rec: Recording) -> tuple[float, float]:
    ekf = run_ekf(rec)
    smo = run_smoother(rec, initial=ekf)
    return evaluate(rec, ekf, skip=SKIP_S).pos_rms_mm, evaluate(rec, smo, skip=SKIP_S).pos_rms_mm


def renoised(original: Recording, options: SimulationOptions, seed: int) -> Recording:
    """``original`` with its board's noise drawn afresh: the same trial without noise, plus new noise."""
    sigma = options.magnetometer.noise_uT
    clean = every(simulate(dataclasses.replace(options, magnetometer=dataclasses.replace(
        options.magnetometer, noise_uT=0.0))), EVERY_BASE)
    out = dataclasses.replace(original, mag=original.mag.copy())
    rng = np.random.default_rng(1000 + seed)
    out.mag[:, 1:] = clean.mag[:, 1:] + sigma * rng.normal(size=clean.mag[:, 1:].shape)  # NaN rows stay NaN
    return out


def roundtrip(seeds, duration, board_every=EVERY_BOARD, estimate_clock=True, conditions=(1, 2, 3)) -> None:
    print(f"{'cond':>4}{'seed':>5}{'clock':>8}{'EKF orig':>10}{'EKF imp':>9}{'ratio':>7}{'rounded':>9}{'renoised':>9}"
          f"{'smoother orig':>15}{'imp':>7}{'ratio':>7}{'rounded':>9}{'renoised':>9}")
    for condition in conditions:
        for seed in seeds:
            options = SimulationOptions(condition=condition, seed=seed, duration=duration, rate=FINE, mag_unit="uT",
                                        imu=_imu_at_60hz())
            fine = simulate(options)
            original = every(fine, EVERY_BASE)
            with tempfile.TemporaryDirectory() as d:
                # Condition 1's trunk hardly turns: its board clock is given (as from an earlier trial).
                given = f"{{ offset = {BOARD_OFFSET - 100.0 + 429496.0} }}"
                clock = "estimate" if condition != 1 and estimate_clock else given
                cfg = write_trial_exports(d, fine, every_base=EVERY_BASE, every_board=board_every,
                                          board_offset=BOARD_OFFSET, board_clock=clock)
                result = import_csv(cfg)
                imported = with_reference(result.recording, original)
            # The estimated clock's error [ms]: board time 100 s is the base's first sample + BOARD_OFFSET.
            clock = "given" if not result.alignments else \
                f"{1e3 * (result.alignments['magnetometers[0]'].to_base_time(100.0) - imported.time[0] - BOARD_OFFSET):+.1f}ms"
            # Control: the original with only the board's rounding to counts (the estimators' sensitivity).
            rounded = dataclasses.replace(original, mag=original.mag.copy())
            rounded.mag[:, 1:] = np.round(rounded.mag[:, 1:] / HMC_UT_PER_COUNT) * HMC_UT_PER_COUNT
            (e0, s0), (e1, s1), (e2, s2) = errors(original), errors(imported), errors(rounded)
            e3, s3 = errors(renoised(original, options, seed))
            print(f"{condition:>4}{seed:>5}{clock:>8}{e0:>8.1f}mm{e1:>7.1f}mm{e1 / e0:>7.3f}{e2 / e0:>9.3f}{e3 / e0:>9.3f}"
                  f"{s0:>13.1f}mm{s1:>5.1f}mm{s1 / s0:>7.3f}{s2 / s0:>9.3f}{s3 / s0:>9.3f}", flush=True)


def _exact_geometry(rec: Recording) -> Recording:
    """``rec`` with the setup's moment, magnet offset and magnetometer positions at the truth (sigmas kept)."""
    truth = rec.reference.setup
    return dataclasses.replace(rec, setup=dataclasses.replace(
        rec.setup, magnet_moment=truth.magnet_moment, magnet_position=truth.magnet_position,
        mag_position=truth.mag_position))


def calibration(seeds, duration, gradient: float | None = None) -> None:
    print(f"{'seed':>5}{'cal |B| RMS':>13}{'EKF':>9}{'smoother':>10}{'ratio':>7}{'maps exact':>12}"
          f"{'|dm| file':>11}{'sigma_m post/prior':>20}{'exact geometry: EKF':>21}{'smoother':>10}{'ratio':>7}")
    field_gradient = {} if gradient is None else {"gradient_uT_per_m": float(gradient)}
    for seed in seeds:
        fine = simulate(SimulationOptions(
            condition=2, seed=seed, duration=duration, rate=FINE, mag_unit="uT", imu=_imu_at_60hz(),
            magnetometer=MagnetometerErrorOptions(scale_sigma=0.0, cross_axis_sigma=0.0, **field_gradient),
            lab_seed=100 + seed))
        rng = np.random.default_rng(500 + seed)
        L = fine.setup.n_mag
        S = np.array([soft_iron_map(rng, 0.05, 3.0) for _ in range(L)])
        offsets = 10.0 * rng.normal(size=(L, 3))
        raw = lab_raw_readings(fine.mag, S, offsets)
        trial = simulate_calibration_trial(CalibrationTrialOptions(
            seed=seed, n_mag=L, soft_iron=S, hard_iron=offsets, mag_orientation=fine.reference.setup.mag_orientation))
        cal = calibrate_recording(trial)
        with tempfile.TemporaryDirectory() as d:
            write_calibration(f"{d}/cal.toml", cal)
            cfg = write_trial_exports(d, fine, mag_uT=raw, every_base=EVERY_BASE, every_board=EVERY_BOARD,
                                      calibration="cal.toml")
            rec = with_reference(import_csv(cfg).recording, every(fine, EVERY_BASE))
        ekf_est = run_ekf(rec)
        smo_est = run_smoother(rec, SmootherOptions(calibration_covariance=True), initial=ekf_est)
        ekf, smo = evaluate(rec, ekf_est, skip=SKIP_S).pos_rms_mm, evaluate(rec, smo_est, skip=SKIP_S).pos_rms_mm
        # The calibration taken as exact: no mag_map, mag_gain 0 (the maps are not estimated).
        sigma = {k: v for k, v in rec.setup.sigma.items() if k != "mag_map"}
        exact = dataclasses.replace(rec, setup=dataclasses.replace(rec.setup, sigma={**sigma, "mag_gain": 0.0}))
        smo_exact = evaluate(exact, run_smoother(exact, initial=ekf_est), skip=SKIP_S).pos_rms_mm
        dm = 1e3 * np.linalg.norm(rec.reference.setup.magnet_position - rec.setup.magnet_position)
        post = smo_est.extra[Extra.CALIBRATION_SIGMA + "magnet_position"]
        prior = float(setup_sigma(rec.setup, "magnet_position"))
        geo = _exact_geometry(rec)
        geo_ekf = run_ekf(geo)
        e_geo = evaluate(geo, geo_ekf, skip=SKIP_S).pos_rms_mm
        s_geo = evaluate(geo, run_smoother(geo, initial=geo_ekf), skip=SKIP_S).pos_rms_mm
        rms_after = max(f.rms_after for f in cal.magnetometers)
        print(f"{seed:>5}{rms_after:>10.3f} uT{ekf:>7.1f}mm{smo:>8.1f}mm{smo / ekf:>7.2f}{smo_exact:>10.1f}mm"
              f"{dm:>9.1f}mm{'  ' + ' '.join(f'{v / prior:.2f}' for v in post):>20}"
              f"{e_geo:>19.1f}mm{s_geo:>8.1f}mm{s_geo / e_geo:>7.2f}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", nargs="+", default=["roundtrip", "calibration"], choices=["roundtrip", "calibration"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--duration", type=float, default=70.0)
    parser.add_argument("--board-every", type=int, default=EVERY_BOARD,
                        help=f"the board samples every this many {FINE:g} Hz samples ({EVERY_BASE}: the IMUs' rate)")
    parser.add_argument("--given-clock", action="store_true", help="give the board's clock instead of estimating it")
    parser.add_argument("--gradient", type=float, default=None, metavar="UT_PER_M",
                        help="part calibration: the earth field's gradient (default: the simulator's)")
    parser.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3],
                        help="conditions of the round trip")
    args = parser.parse_args(argv)
    if "roundtrip" in args.part:
        print(f"board at {FINE / args.board_every:g} Hz, IMUs at {FINE / EVERY_BASE:g} Hz, board clock "
              + ("given" if args.given_clock else "estimated (given in condition 1)"))
        roundtrip(args.seeds, args.duration, args.board_every, not args.given_clock, args.conditions)
    if "calibration" in args.part:
        calibration(args.seeds, args.duration, args.gradient)
    print(f"(position RMS after the first {SKIP_S:g} s; {args.duration:g} s trials)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
