"""Per-magnetometer detection of local magnetic disturbances (Kortier et al., discussion).

A ferromagnetic object near one magnetometer biases that magnetometer only:
after a first solve (without self-calibration, so a disturbance cannot be
absorbed trial-wide) its whitened residual stays far above those of the other
magnetometers for as long as the object is there, while the magnet's model
errors and noise affect all magnetometers alike. The test is robust and
relative: per magnetometer, the running median of its whitened residual over a
centred window, compared with the median of the other magnetometers' running
medians at the same time. Flagged readings are left out of the final solve.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import label, maximum_filter1d


def running_median(x: np.ndarray, width: int) -> np.ndarray:
    """Centred running median of (N,) ``x`` over ``width`` samples, NaN ignored (NaN where all are)."""
    n = x.size
    h = width // 2
    pad = np.r_[np.full(h, np.nan), x, np.full(h, np.nan)]
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1)[:n]
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(win, axis=1)


def whitened_residual(res: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(N, L) RMS over the axes of the residuals (N, L, 3) in units of their sigma (N, L)."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.sqrt(np.nanmean(np.square(res), axis=-1)) / sigma


def detect_disturbed(r: np.ndarray, dt: float, window_s: float = 1.0, ratio: float = 3.0,
                     floor: float = 3.0) -> np.ndarray:
    """(N, L) bool: readings of a magnetometer whose residual is far above the others'.

    Parameters
    ----------
    r : (N, L) array
        Whitened residual per sample and magnetometer (NaN where not used).
    dt : float, s
        Sample interval.
    window_s : float, s
        Length of the running median; the flags are widened by half of it on each side.
    ratio : float
        Flagged where a magnetometer's running median exceeds this many times
        the median of the others' ...
    floor : float
        ... and this many sigmas (noise-level residuals are never flagged).
        A flagged stretch continues while both tests hold at half the thresholds (hysteresis).
    """
    n, L = r.shape
    out = np.zeros((n, L), dtype=bool)
    if L < 2:
        return out
    width = max(3, int(round(window_s / dt)) | 1)
    med = np.stack([running_median(r[:, l], width) for l in range(L)], axis=1)
    for l in range(L):
        others = np.delete(med, l, axis=1)
        with np.errstate(all="ignore"):
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                ref = np.nanmedian(others, axis=1)
        m = np.where(np.isfinite(med[:, l]), med[:, l], 0.0)
        above = lambda f: (m > f * floor) & ~(m <= f * ratio * ref)
        strong, weak = above(1.0), above(0.5)
        # Hysteresis: a disturbance persists, so a flagged stretch extends while the residual stays at
        # half the thresholds (the disturbed magnetometer also pulls the others' residuals up).
        lab, _ = label(weak | strong)
        flag = np.isin(lab, np.unique(lab[strong])) & (lab > 0)
        out[:, l] = maximum_filter1d(flag.astype(np.uint8), width, mode="nearest").astype(bool)
    return out
