"""Bounded, validating access to the TOML files fgtrack reads (setup, import, marker map, calibration).

Every problem is an :class:`~fgtrack.errors.InputError` whose message begins
with the file and the dotted key it concerns (``"setup.toml: magnet.diameter:
-0.01, expected a positive number"``) or, for a syntax error, the file and the
parser's line and column. Unknown keys are refused too: in a configuration a
misspelt key silently falling back to a default is the worse failure.
"""

from __future__ import annotations

import math
import os
import tomllib

import numpy as np

from fgtrack.errors import InputError

#: Largest TOML file read [bytes]: configurations are a few kB; anything far larger is not one.
MAX_TOML_BYTES = 4 * 2**20


def read_toml(path) -> "Table":
    """The top-level table of the TOML file ``path``, after checking its size.

    Raises
    ------
    InputError
        If the file is missing, too large to be a configuration, not UTF-8 or not TOML.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    size = os.path.getsize(path)
    if size > MAX_TOML_BYTES:
        raise InputError(f"{path}: {size} bytes, too large for a configuration file (at most {MAX_TOML_BYTES})")
    with open(path, "rb") as fh:
        raw = fh.read(MAX_TOML_BYTES + 1)
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: invalid TOML: {exc}") from None
    except RecursionError:  # arrays or tables nested thousands deep: no configuration looks like that
        raise InputError(f"{path}: invalid TOML: nested too deeply") from None
    return Table(data, path, "")


class Table:
    """One TOML table with the file and key path it came from, for messages.

    Access marks keys as used; :meth:`finish` refuses keys nobody asked for.
    """

    def __init__(self, data: dict, file: str, prefix: str):
        self.data = data
        self.file = file
        self.prefix = prefix
        self._used: set[str] = set()

    # ---------------------------------------------------------------- messages

    def where(self, key: str | None = None) -> str:
        """``"FILE: a.b.key"`` (or ``"FILE"`` at the top level without a key)."""
        name = ".".join(p for p in (self.prefix, key) if p)
        return f"{self.file}: {name}" if name else self.file

    def error(self, key: str | None, problem: str) -> InputError:
        return InputError(f"{self.where(key)}: {problem}")

    # ---------------------------------------------------------------- access

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def keys(self):
        return self.data.keys()

    def raw(self, key: str, default=None):
        self._used.add(key)
        return self.data.get(key, default)

    def require(self, key: str):
        if key not in self.data:
            raise self.error(key, "missing")
        return self.raw(key)

    def table(self, key: str, required: bool = True) -> "Table | None":
        value = self.require(key) if required else self.raw(key)
        if value is None:
            return None
        if not isinstance(value, dict):
            raise self.error(key, f"{_kind(value)}, expected a table")
        return Table(value, self.file, ".".join(p for p in (self.prefix, key) if p))

    def tables(self, key: str, required: bool = True) -> list["Table"]:
        """An array of tables (``[[key]]``)."""
        value = self.require(key) if required else self.raw(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"{_kind(value)}, expected an array of tables ([[{key}]])")
        base = ".".join(p for p in (self.prefix, key) if p)
        return [Table(v, self.file, f"{base}[{i}]") for i, v in enumerate(value)]

    def string(self, key: str, default=None, choices=None) -> str | None:
        value = self.require(key) if default is None and key not in self.data else self.raw(key, default)
        if value is None:
            return None
        if not isinstance(value, str):
            raise self.error(key, f"{_kind(value)}, expected a string")
        if choices is not None and value not in choices:
            raise self.error(key, f"{value!r}, expected one of {', '.join(repr(c) for c in choices)}")
        return value

    def number(self, key: str, default=None, positive: bool = False, nonnegative: bool = False,
               required: bool = False) -> float | None:
        value = self.require(key) if required else self.raw(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"{_kind(value)}, expected a finite number")
        if positive and not value > 0:
            raise self.error(key, f"{value!r}, expected a positive number")
        if nonnegative and value < 0:
            raise self.error(key, f"{value!r}, expected a non-negative number")
        return float(value)

    def integer(self, key: str, default=None, minimum: int | None = None) -> int | None:
        value = self.raw(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"{_kind(value)}, expected an integer")
        if minimum is not None and value < minimum:
            raise self.error(key, f"{value}, expected at least {minimum}")
        return int(value)

    def boolean(self, key: str, default: bool) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"{_kind(value)}, expected true or false")
        return value

    def array(self, key: str, shape: tuple, required: bool = True, default=None) -> np.ndarray | None:
        """A numeric array of ``shape`` (``None`` in a shape: any length)."""
        value = self.require(key) if required else self.raw(key, default)
        if value is None:
            return None
        try:
            a = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(key, f"expected numbers of shape {_shape_str(shape)}") from None
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            raise self.error(key, f"shape {a.shape}, expected {_shape_str(shape)}")
        if not np.all(np.isfinite(a)):
            raise self.error(key, "expected finite numbers")
        return a

    def strings(self, key: str, length: int | None = None, required: bool = True) -> list[str] | None:
        value = self.require(key) if required else self.raw(key)
        if value is None:
            return None
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.error(key, f"{_kind(value)}, expected a string or an array of strings")
        if length is not None and len(value) != length:
            raise self.error(key, f"{len(value)} names, expected {length}")
        return list(value)

    def path(self, key: str, required: bool = True) -> str | None:
        """A file name, relative to the TOML file's directory unless absolute."""
        name = self.string(key) if required else self.string(key, default="") or None
        if name is None:
            return None
        return name if os.path.isabs(name) else os.path.join(os.path.dirname(os.path.abspath(self.file)), name)

    def finish(self) -> None:
        """Refuse keys of this table that nothing read (misspellings)."""
        unknown = [k for k in self.data if k not in self._used]
        if unknown:
            raise self.error(unknown[0], "unknown key")


def _kind(value) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return repr(value)


def _shape_str(shape) -> str:
    items = ["n" if s is None else str(s) for s in shape]
    return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"
