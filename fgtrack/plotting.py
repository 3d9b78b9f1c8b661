"""Figures like the paper's Figs. 4-8, with matplotlib.

Every function builds a :class:`matplotlib.figure.Figure` attached to an Agg canvas
(never through pyplot), so nothing here selects a backend, opens a window or
depends on global state; :func:`save_figure` writes PNG, PDF or SVG by extension.
Importing this module does not import matplotlib.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from fgtrack.evaluation import SNR_THRESHOLD_DB, error_series, recording_snr_db, snr_above
from fgtrack.types import Estimate, Recording

#: Colours of the estimates, in order (the paper draws its estimate in red).
COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
REFERENCE_STYLE = dict(color="0.45", linestyle="--", linewidth=1.3)
SHADE_STYLE = dict(color="0.82", alpha=0.6, linewidth=0, zorder=0)
_FONT = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 9}


def new_figure(width: float, height: float):
    """An empty figure (inches) on an Agg canvas, independent of pyplot."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def check_figure_path(path) -> str:
    """``path`` as a string; InputError unless its extension is a figure format (.png, .pdf, .svg)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".png", ".pdf", ".svg"):
        from fgtrack.errors import InputError

        raise InputError(f"{path}: unknown figure format {ext or '(none)'!r}, expected .png, .pdf or .svg")
    return path


def save_figure(fig, path, dpi: int = 150) -> None:
    """Write ``fig`` to ``path`` atomically; the format follows the extension (.png, .pdf, .svg)."""
    path = check_figure_path(path)
    ext = os.path.splitext(path)[1].lower()
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    # written whole or not at all: a temporary file beside it, then renamed
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.tmp{ext}")
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def intervals(time: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Start and end times of the runs of True in ``mask`` (each run extended by half a period)."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    half = 0.5 * float(np.median(np.diff(time))) if time.size > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(float(time[a]) - half, float(time[b - 1]) + half) for a, b in zip(edges[::2], edges[1::2])]


def shaded_samples(snr: np.ndarray, threshold_db: float = SNR_THRESHOLD_DB) -> np.ndarray:
    """Samples to shade: some magnetometer's SNR above the threshold, (N, L) -> (N,) bool.

    A sample in which every magnetometer is missing (packet loss) keeps the state
    of the sample before it, so that dropouts do not cut the shaded periods.
    """
    above = snr_above(snr, threshold_db)
    valid = np.isfinite(snr).any(axis=-1)
    if valid.all() or not valid.any():
        return above
    idx = np.where(valid, np.arange(valid.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return above[idx]


def _angle_deg(q: np.ndarray) -> np.ndarray:
    """Total rotation angle (axis-angle) of unit quaternions [deg]."""
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0])))


def plot_timeseries(
    recording: Recording,
    estimates: Sequence[Estimate],
    labels: Sequence[str] | None = None,
    skip: float = 0.0,
    title: str | None = None,
    snr_threshold_db: float = SNR_THRESHOLD_DB,
):
    """The time-series figure of one trial (paper Figs. 4-7), several estimates overlaid.

    Left column: distance ``|p_tb|``, the 3-D position error, and the position
    components x, y, z (frame b), all in mm. Right column: the total angle of the
    relative orientation ``q_bt`` and its error, the total angle of the global
    orientation ``q_gb`` and its error, in degrees, and the SNR (eq. 23) of each
    magnetometer. Estimates in colour, the reference grey dashed; periods in which
    some magnetometer's SNR exceeds the threshold are shaded grey in every panel.
    For estimates that record which magnetometers they used (the EKF's
    ``extra["mag_status"]``), a bottom panel shows per magnetometer when its
    readings were used, used with inflated noise, or excluded (e.g. a locally
    disturbed magnetometer).

    Parameters
    ----------
    recording : Recording
        Its reference is drawn (if any) and its magnetometers give the SNR shading.
    estimates : sequence of Estimate
    labels : sequence of str, optional
        Legend entries; default each estimate's ``method``.
    skip : float, s
        Start the plot this long after the recording's first sample.
    title : str, optional

    A trunk-only recording, or a trunk-only estimate among ``estimates``, gets
    :func:`plot_orientation_timeseries` instead.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    if recording.trunk_only or any(e.trunk_only for e in estimates):
        return plot_orientation_timeseries(recording, estimates, labels=labels, skip=skip, title=title)
    labels = list(labels) if labels is not None else [e.method for e in estimates]
    t_min = float(recording.time[0]) + skip
    ref = recording.reference
    snr = recording_snr_db(recording)
    keep_rec = recording.time >= t_min
    shade = intervals(recording.time[keep_rec], shaded_samples(snr[keep_rec], snr_threshold_db))

    with_status = [(k, est) for k, est in enumerate(estimates) if _mag_status(est) is not None]
    with matplotlib.rc_context(_FONT):
        fig = new_figure(12.0, 10.5 + (1.6 if with_status else 0.0))
        grid = fig.add_gridspec(5 + bool(with_status), 2, height_ratios=[1.0] * 5 + ([0.8] if with_status else []))
        axes = np.empty((5, 2), dtype=object)
        for i in range(5):
            for j in range(2):
                axes[i, j] = fig.add_subplot(grid[i, j], sharex=axes[0, 0] if i or j else None)
                if i < 4:
                    axes[i, j].tick_params(labelbottom=False)
        panels = list(axes.flat)
        if with_status:
            use_ax = fig.add_subplot(grid[5, :], sharex=axes[0, 0])
            panels.append(use_ax)
        left = ["distance |p| [mm]", "position error [mm]", "x [mm]", "y [mm]", "z [mm]"]
        right = ["relative angle [deg]", "relative error [deg]", "global angle [deg]",
                 "global error [deg]", "SNR [dB]"]
        for ax, lab in zip(axes[:, 0], left):
            ax.set_ylabel(lab)
        for ax, lab in zip(axes[:, 1], right):
            ax.set_ylabel(lab)
        for ax in panels:
            for a, b in shade:
                ax.axvspan(a, b, **SHADE_STYLE)
            ax.grid(True, linewidth=0.4, alpha=0.5)
        axes[0, 0].set_title("hand position relative to the trunk (frame b)")
        axes[0, 1].set_title("relative (hand-trunk) and global (trunk) orientation")

        for k, (est, lab) in enumerate(zip(estimates, labels)):
            color = COLORS[k % len(COLORS)]
            style = dict(color=color, linewidth=1.0)
            ke = est.time >= t_min
            te = est.time[ke]
            axes[0, 0].plot(te, 1e3 * np.linalg.norm(est.p_tb[ke], axis=-1), **style)
            for i in range(3):
                axes[2 + i, 0].plot(te, 1e3 * est.p_tb[ke, i], **style)
            axes[0, 1].plot(te, _angle_deg(est.q_bt[ke]), **style)
            axes[2, 1].plot(te, _angle_deg(est.q_gb[ke]), **style)
            if ref is not None:
                s = error_series(ref, est, t_min=t_min)
                axes[1, 0].plot(s.time, s.pos_err_mm, **style)
                axes[1, 1].plot(s.time, s.rel_err_deg, **style)
                axes[3, 1].plot(s.time, s.glob_err_deg, **style)
        if ref is not None:
            kr = ref.time >= t_min
            tr = ref.time[kr]
            axes[0, 0].plot(tr, 1e3 * np.linalg.norm(ref.p_tb[kr], axis=-1), **REFERENCE_STYLE, zorder=3)
            for i in range(3):
                axes[2 + i, 0].plot(tr, 1e3 * ref.p_tb[kr, i], **REFERENCE_STYLE, zorder=3)
            axes[0, 1].plot(tr, _angle_deg(ref.q_bt[kr]), **REFERENCE_STYLE, zorder=3)
            axes[2, 1].plot(tr, _angle_deg(ref.q_gb[kr]), **REFERENCE_STYLE, zorder=3)

        if ref is None or not estimates:
            for ax in (axes[1, 0], axes[1, 1], axes[3, 1]):
                ax.text(0.5, 0.5, "no reference" if ref is None else "no estimate", transform=ax.transAxes,
                        ha="center", va="center", color="0.4")
        for ax in (axes[1, 0], axes[1, 1], axes[3, 1]):
            ax.set_ylim(bottom=0)

        ax = axes[4, 1]
        tk = recording.time[keep_rec]
        mag_colors = ("0.15", "0.4", "0.6", "0.75")
        for l in range(snr.shape[1]):
            ax.plot(tk, snr[keep_rec, l], color=mag_colors[l % len(mag_colors)], linewidth=0.8,
                    label=f"magnetometer {l}")
        ax.axhline(snr_threshold_db, color="k", linestyle=":", linewidth=1.0, label=f"{snr_threshold_db:g} dB")
        finite = snr[keep_rec][np.isfinite(snr[keep_rec])]
        if finite.size:  # headroom for the legend
            lo, hi = min(float(finite.min()), 0.0), max(float(finite.max()), snr_threshold_db)
            ax.set_ylim(lo - 0.05 * (hi - lo + 1e-9), hi + 0.45 * (hi - lo + 1e-9))
        if snr.shape[1] <= 6:
            ax.legend(loc="upper right", ncols=min(4, snr.shape[1] + 1), fontsize=7, framealpha=0.9)
        # each column has its own time axis: the magnetometer-use panel spans both, at another scale
        for ax in axes[-1]:
            ax.set_xlabel("time [s]")
        if with_status:
            _plot_magnetometer_use(use_ax, with_status, labels, t_min)
            use_ax.set_xlabel("time [s]")
        if tk.size:
            axes[0, 0].set_xlim(tk[0], tk[-1])

        _legend(fig, labels, reference=ref is not None, shade=f"SNR > {snr_threshold_db:g} dB")
        if title:
            fig.suptitle(title)
    return fig


#: Shading of the magnetometer-use panel by ``extra["mag_status"]`` code (1 used, 3 used inflated, 2 excluded).
_USE_STYLES = ((1, "used", 0.85), (3, "used, noise inflated", 0.35), (2, "excluded (failed its gate)", None))


def _mag_status(est: Estimate) -> np.ndarray | None:
    """An estimate's (N, L) per-magnetometer update status (``extra["mag_status"]``, :func:`fgtrack.ekf.run_ekf`), or None."""
    status = est.extra.get("mag_status") if est.extra else None
    if status is None:
        return None
    status = np.asarray(status)
    return status if status.ndim == 2 and status.shape[0] == est.time.shape[0] else None


#: Shading of the fix row by the EKF's ``extra["lost"]`` and ``extra["acquiring"]``.
_FIX_STYLES = (("lost", "no fix (position held)", "0.45"), ("acquiring", "hypotheses tested", "tab:olive"))


def _plot_magnetometer_use(ax, with_status, labels: Sequence[str], t_min: float) -> None:
    """One band per (estimate, magnetometer): when the estimate used, inflated or excluded its readings;
    and, where the estimate records them, one for when it had no fix or tested hypotheses."""
    from matplotlib.patches import Patch

    ticks, names, y = [], [], 0.0
    fix_rows = False
    for k, est in with_status:
        status = _mag_status(est)
        keep = est.time >= t_min
        t, st = est.time[keep], status[keep]
        color = COLORS[k % len(COLORS)]
        prefix = f"{labels[k]} " if len(with_status) > 1 else ""
        for l in range(st.shape[1]):
            for code, _, alpha in _USE_STYLES:
                spans = [(a, b - a) for a, b in intervals(t, st[:, l] == code)]
                if spans:
                    ax.broken_barh(spans, (y - 0.4, 0.8), facecolors=color if alpha else "k", alpha=alpha or 1.0,
                                   linewidth=0)
            ticks.append(y)
            names.append(f"{prefix}m{l}" if prefix else f"magnetometer {l}")
            y += 1.0
        flags = {key: np.asarray(est.extra[key])[keep] for key, _, _ in _FIX_STYLES
                 if key in est.extra and np.shape(est.extra[key]) == est.time.shape}
        if flags:
            fix_rows = True
            for key, _, fc in _FIX_STYLES:
                spans = [(a, b - a) for a, b in intervals(t, flags.get(key, np.zeros(t.shape)) != 0)]
                if spans:
                    ax.broken_barh(spans, (y - 0.4, 0.8), facecolors=fc, alpha=0.8, linewidth=0)
            ticks.append(y)
            names.append(f"{prefix}fix")
            y += 1.0
        y += 0.5
    ax.set_yticks(ticks, names, fontsize=7)
    ax.set_ylim(y - 0.4, -0.6)
    ax.set_ylabel("magnetometer use")
    color = COLORS[with_status[0][0] % len(COLORS)]
    handles = [Patch(facecolor=color if a else "k", alpha=a or 1.0) for _, _, a in _USE_STYLES]
    texts = [name for _, name, _ in _USE_STYLES]
    if fix_rows:
        handles += [Patch(facecolor=fc, alpha=0.8) for _, _, fc in _FIX_STYLES]
        texts += [name for _, name, _ in _FIX_STYLES]
    ax.legend(handles, texts, loc="upper right", ncols=3, fontsize=7, framealpha=0.9)


def _legend(fig, labels: Sequence[str], reference: bool, shade: str | None) -> None:
    """One legend below the axes: the estimates' colours, the reference's style, the shaded periods."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=COLORS[k % len(COLORS)], linewidth=1.5) for k in range(len(labels))]
    names = list(labels)
    if reference:
        handles.append(Line2D([], [], **REFERENCE_STYLE))
        names.append("reference")
    if shade is not None:
        handles.append(Patch(facecolor=SHADE_STYLE["color"], alpha=SHADE_STYLE["alpha"]))
        names.append(shade)
    if handles:
        fig.legend(handles, names, loc="outside lower center", ncols=len(names), frameon=False)


def _with_breaks(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``t, y`` with a NaN after every step longer than 1.5 median periods, so lines break at gaps."""
    if t.size < 2:
        return t, y
    cut = np.flatnonzero(np.diff(t) > 1.5 * np.median(np.diff(t))) + 1
    return np.insert(t, cut, np.nan), np.insert(np.asarray(y, dtype=float), cut, np.nan)


def plot_orientation_timeseries(
    recording: Recording,
    estimates: Sequence[Estimate],
    labels: Sequence[str] | None = None,
    skip: float = 0.0,
    title: str | None = None,
):
    """Global orientation errors over time (trunk-only recordings), several estimates overlaid.

    Rows: the total error angle of ``q_err = q_gb_est q_gb_ref^-1``, its heading
    part ``2 atan(|z/w|)`` and its inclination part ``2 acos(sqrt(w^2 + z^2))``
    (degrees; the BROAD paper's metrics), and the base gyroscope's rate
    ``|omega_b|`` [rad/s] for context. Where the reference has ``valid``, the
    samples that do not count are shaded grey; lines break where the reference
    has no sample (markers lost).

    Parameters
    ----------
    recording : Recording
    estimates : sequence of Estimate
    labels : sequence of str, optional
        Legend entries; default each estimate's ``method``.
    skip : float, s
        Start the plot this long after the recording's first sample.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    labels = list(labels) if labels is not None else [e.method for e in estimates]
    t_min = float(recording.time[0]) + skip
    ref = recording.reference
    with matplotlib.rc_context(_FONT):
        fig = new_figure(11.0, 8.0)
        axes = fig.subplots(4, 1, sharex=True)
        names = ["global orientation error [deg]", "heading error [deg]", "inclination error [deg]",
                 "|gyroscope| [rad/s]"]
        for ax, name in zip(axes, names):
            ax.set_ylabel(name)
            ax.grid(True, linewidth=0.4, alpha=0.5)
        axes[0].set_title("trunk orientation in frame g: error of q_gb against the reference")
        shade = []
        if ref is not None and ref.valid is not None:
            kr = ref.time >= t_min
            shade = intervals(ref.time[kr], ~ref.valid[kr])
        for ax in axes:
            for a, b in shade:
                ax.axvspan(a, b, **SHADE_STYLE)
        for k, (est, lab) in enumerate(zip(estimates, labels)):
            if ref is None:
                break
            style = dict(color=COLORS[k % len(COLORS)], linewidth=0.9)
            s = error_series(ref, est, t_min=t_min)
            for ax, y in zip(axes, (s.glob_err_deg, s.heading_err_deg, s.incl_err_deg)):
                ax.plot(*_with_breaks(s.time, y), **style)
        if ref is None or not estimates:
            for ax in axes[:3]:
                ax.text(0.5, 0.5, "no reference" if ref is None else "no estimate", transform=ax.transAxes,
                        ha="center", va="center", color="0.4")
        for ax in axes[:3]:
            ax.set_ylim(bottom=0)
        keep = recording.time >= t_min
        tk = recording.time[keep]
        axes[3].plot(tk, np.linalg.norm(recording.base_gyr[keep], axis=-1), color="0.3", linewidth=0.7)
        axes[3].set_xlabel("time [s]")
        if tk.size:
            axes[0].set_xlim(tk[0], tk[-1])
        _legend(fig, labels, reference=False, shade="not counted (outside /reference/valid)" if shade else None)
        if title:
            fig.suptitle(title)
    return fig


def plot_error_boxes(groups: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]], title: str | None = None):
    """Box plots of the error distributions (paper Fig. 8).

    Parameters
    ----------
    groups : mapping column title -> (mapping box label -> errors)
        One column per condition; in each, one box per label (e.g. ``"EKF 4"``,
        ``"smoother 4"``, ``"EKF 1"``, ``"smoother 1"``); ``errors`` has the arrays
        ``pos_err_mm``, ``rel_err_deg`` and ``glob_err_deg`` (samples pooled over
        trials; NaN ignored).

    Boxes at the quartiles with the median, whiskers to the most extreme sample
    within 1.5 interquartile ranges (outliers are not drawn; they would be
    thousands of points).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    rows = [("pos_err_mm", "position error [mm]"), ("rel_err_deg", "relative orientation error [deg]"),
            ("glob_err_deg", "global orientation error [deg]")]
    cols = list(groups)
    with matplotlib.rc_context(_FONT):
        fig = new_figure(max(4.5, 3.4 * len(cols)), 8.0)
        axes = np.atleast_2d(fig.subplots(len(rows), len(cols), squeeze=False))
        for j, col in enumerate(cols):
            boxes = groups[col]
            names = list(boxes)
            for i, (key, ylabel) in enumerate(rows):
                ax = axes[i, j]
                data = [np.asarray(boxes[n][key])[np.isfinite(boxes[n][key])] for n in names]
                colors = [COLORS[k % len(COLORS)] for k in range(len(names))]
                present = [k for k, d in enumerate(data) if d.size]
                if present:
                    bp = ax.boxplot([data[k] for k in present], positions=[k + 1 for k in present], widths=0.6,
                                    showfliers=False, patch_artist=True, medianprops=dict(color="k"))
                    for patch, k in zip(bp["boxes"], present):
                        patch.set_facecolor(colors[k])
                        patch.set_alpha(0.55)
                ax.set_xticks(range(1, len(names) + 1), names, rotation=20)
                ax.set_xlim(0.4, len(names) + 0.6)
                ax.set_ylim(bottom=0)
                ax.grid(True, axis="y", linewidth=0.4, alpha=0.5)
                if j == 0:
                    ax.set_ylabel(ylabel)
                if i == 0:
                    ax.set_title(col)
        if title:
            fig.suptitle(title)
    return fig
