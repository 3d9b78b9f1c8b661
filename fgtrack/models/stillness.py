"""GLRT stillness detector (Skog et al., 2010, "Zero-velocity detection: an algorithm evaluation").

Over a window of W samples the statistic is

    T = 1/W sum_k ( |y_a,k - g ybar_a/|ybar_a||^2 / sigma_a^2 + |y_w,k|^2 / sigma_w^2 )

and the unit is declared still when ``T < threshold``. For a still unit with
white noise, ``W T`` is chi-square with ``6W - 2`` degrees of freedom (the
accelerometer term loses the two directions estimated from the mean), so a
threshold for a chosen false-alarm probability follows in closed form.

Lost (NaN) samples are left out of their windows: with c valid samples the
mean runs over those c and the threshold is that of a c-sample window, so a
wireless unit that drops one packet in ten is still judged on the rest
(windows with fewer than ``min_valid_share`` of W valid are not judged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri


@dataclass
class GlrtOptions:
    """Options of the stillness detector.

    Attributes
    ----------
    window : int
        W, samples per window (odd is natural for a centred window).
    sigma_acc : float, m/s^2
        Accelerometer noise that still data is expected to show (sensor noise
        plus tremor); larger accepts more motion as still.
    sigma_gyr : float, rad/s
    false_alarm : float
        Design probability that a still window is called moving; sets the
        threshold unless ``threshold`` is given.
    threshold : float or None
        Explicit threshold on T (overrides ``false_alarm``).
    causal : bool
        Trailing window (for a filter) instead of a centred one (for a smoother).
    min_valid_share : float
        A window is judged only if at least this share of its W samples (and
        at least 2) is valid; the others get T = inf ("moving").
    """

    window: int = 9
    sigma_acc: float = 0.05
    sigma_gyr: float = 0.02
    false_alarm: float = 0.01
    threshold: float | None = None
    causal: bool = False
    min_valid_share: float = 0.5

    def resolved_threshold(self, valid: int | np.ndarray | None = None) -> float | np.ndarray:
        """Threshold on T; for windows of ``valid`` valid samples if given (default all W)."""
        if self.threshold is not None:
            return float(self.threshold) if valid is None else np.full(np.shape(valid), float(self.threshold))
        if valid is None:
            return glrt_threshold(self.window, self.false_alarm)
        valid = np.asarray(valid)
        table = np.full(self.window + 1, np.inf)
        for c in range(self.min_valid(), self.window + 1):
            table[c] = glrt_threshold(c, self.false_alarm)
        return table[np.clip(valid, 0, self.window)]

    def min_valid(self) -> int:
        """Fewest valid samples a window must hold to be judged."""
        return max(2, int(np.ceil(self.min_valid_share * self.window - 1e-9)))


def glrt_threshold(window: int, false_alarm: float) -> float:
    """Threshold on T for a design false-alarm probability on still, white-noise data."""
    return float(chdtri(6 * window - 2, false_alarm) / window)


def glrt_statistic(acc, gyr, gravity: float, options: GlrtOptions) -> np.ndarray:
    """The GLRT statistic T for every sample.

    Parameters
    ----------
    acc : (N, 3) array, m/s^2
    gyr : (N, 3) array, rad/s (bias-corrected if a bias is known)
    gravity : float, m/s^2
    options : GlrtOptions

    Returns
    -------
    (N,) array
        T of the window ending at (causal) or centred on each sample, its sum
        over the window's valid samples divided by their number; inf where the
        window is incomplete or holds fewer than ``options.min_valid()`` valid
        samples.
    """
    return _glrt(acc, gyr, gravity, options)[0]


def _glrt(acc, gyr, gravity: float, options: GlrtOptions) -> tuple[np.ndarray, np.ndarray]:
    """T and the number of valid samples of each window, (N,) float and (N,) int."""
    acc = np.asarray(acc, dtype=float)
    gyr = np.asarray(gyr, dtype=float)
    n, W = acc.shape[0], int(options.window)
    T = np.full(n, np.inf)
    count = np.zeros(n, dtype=int)
    if n < W:
        return T, count
    bad = ~(np.all(np.isfinite(acc), axis=1) & np.all(np.isfinite(gyr), axis=1))
    a = np.where(bad[:, None], 0.0, acc)
    w = np.where(bad[:, None], 0.0, gyr)

    def window_sum(x):
        c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
        return c[W:] - c[:-W]

    s_a = window_sum(a)                                   # (n-W+1, 3)
    s_aa = window_sum(np.sum(a * a, axis=1))
    s_ww = window_sum(np.sum(w * w, axis=1))
    c = W - np.rint(window_sum(bad.astype(float))).astype(int)
    norm = np.linalg.norm(s_a, axis=1)
    # sum |y - g u|^2 = sum |y|^2 - 2 g u.sum(y) + c g^2, with u = sum(y)/|sum(y)|, over the c valid samples.
    acc_term = s_aa - 2.0 * gravity * norm + c * gravity**2
    with np.errstate(divide="ignore", invalid="ignore"):
        stat = (acc_term / options.sigma_acc**2 + s_ww / options.sigma_gyr**2) / c
    stat = np.where(c >= options.min_valid(), stat, np.inf)
    start = W - 1 if options.causal else W // 2
    T[start:start + stat.shape[0]] = stat
    count[start:start + stat.shape[0]] = c
    return T, count


def detect_still(acc, gyr, gravity: float, options: GlrtOptions | None = None) -> np.ndarray:
    """Boolean stillness per sample: ``glrt_statistic(...) < threshold``.

    Parameters
    ----------
    acc : (N, 3) array, m/s^2
    gyr : (N, 3) array, rad/s
    gravity : float, m/s^2
    options : GlrtOptions, optional

    Returns
    -------
    (N,) bool array
    """
    options = options or GlrtOptions()
    T, count = _glrt(acc, gyr, gravity, options)
    return T < options.resolved_threshold(count)
