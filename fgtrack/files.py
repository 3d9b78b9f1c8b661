"""Writing small text files (tables, TOML) whole or not at all."""

from __future__ import annotations

import os
import secrets


def write_text_atomically(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename.

    A reader never sees a half-written file, and a failed write leaves neither
    a partial file nor the temporary one behind.
    """
    path = os.fspath(path)
    tmp = f"{path}.{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
