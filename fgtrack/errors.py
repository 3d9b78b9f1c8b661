"""The one exception type the Python API raises for bad input."""


class InputError(ValueError):
    """Malformed or implausible input: a recording, an estimate file or an option.

    The message names the problem, and for files the HDF5 path it concerns,
    e.g. ``"/base/gyr: shape (10, 2), expected (N, 3)"``. The CLI prints it as
    one line and exits with status 2.
    """
