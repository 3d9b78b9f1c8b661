"""Progress of long work on a terminal (tqdm): shown on a terminal only, never in logs or pipes.

``fgtrack smooth``, ``filter`` and ``reproduce`` and the BROAD experiment report their
progress through :func:`progress_bar`; ``--quiet`` turns it off.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class ProgressBar(tqdm):
    """tqdm that remembers its stream, for messages, also while it does not draw."""

    def __init__(self, *args, file=None, **kwargs):
        self.stream = file
        super().__init__(*args, file=file, **kwargs)

    def message(self, text: str) -> None:
        """A message on the bar's stream, above the bar where it is drawn."""
        tqdm.write(text.rstrip("\n"), file=self.stream)


def progress_bar(total: int | None, desc: str, unit: str = "it", enabled: bool = True, stream=None) -> ProgressBar:
    """A progress bar on ``stream`` (stderr) that draws only when enabled and ``stream`` is a terminal.

    Parameters
    ----------
    total : int or None
        Number of steps; None where it is not known in advance (a counter).
    desc, unit : str
        What the bar counts (``"reproduce"``, ``"trials"``).
    enabled : bool
        False (``--quiet``) never draws.
    stream : file, optional
        Default ``sys.stderr``.

    Returns
    -------
    ProgressBar
        Call ``update(n)`` and ``close()`` (or use it as a context manager); messages go
        through ``bar.message(text)``, which does not garble a drawn bar and is printed
        whether or not the bar draws.
    """
    stream = sys.stderr if stream is None else stream
    tty = bool(getattr(stream, "isatty", lambda: False)())
    return ProgressBar(total=total, desc=desc, unit=unit, file=stream, disable=not (enabled and tty and (total is None or total > 0)),
                dynamic_ncols=True, leave=False)

