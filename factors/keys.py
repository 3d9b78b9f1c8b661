"""Variable keys of the smoother's factor graph, defined in one place.

Every factor and the smoother build keys only through these functions, so a
symbol letter is never reused for two meanings.

==========  ======  ===========================================  ==========
function    symbol  variable                                      type
==========  ======  ===========================================  ==========
trunk_pose  x(k)    trunk (base IMU) pose in g at keyframe k       Pose3
trunk_vel   v(k)    trunk velocity in g [m/s]                      (3,)
trunk_bias  b(j)    trunk IMU bias [acc; gyr], bias block j        ConstantBias
hand_pose   h(k)    hand (target IMU) pose in g                    Pose3
hand_vel    u(k)    hand velocity in g [m/s]                       (3,)
hand_bias   c(j)    hand IMU bias [acc; gyr], bias block j         ConstantBias
earth_field e(j)    earth field (B_x, B_z) of B_g, knot j (/mag)   (2,) B_y = 0
moment      s(0)    magnet moment scale (1 nominal)                (1,)
magnet_off  m(0)    magnet offset p^t_m [m]                        (3,)
mag_pos     p(l)    magnetometer l position p^b_l [m]              (3,)
mag_cal     a(l)    magnetometer l residual map D_l, A_l = I + D_l (9,) row-major
==========  ======  ===========================================  ==========
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np


def _symbol(letter: str):
    high = ord(letter) << 56  # gtsam.Symbol's encoding: the letter in the top byte, the index below

    def key(index: int) -> int:
        return high | int(index)
    key.__doc__ = f"Key ``{letter}(index)``."
    return key


trunk_pose = _symbol("x")
trunk_vel = _symbol("v")
trunk_bias = _symbol("b")
hand_pose = _symbol("h")
hand_vel = _symbol("u")
hand_bias = _symbol("c")
earth_field = _symbol("e")
mag_position = _symbol("p")
mag_calibration = _symbol("a")

#: The single moment-scale and magnet-offset variables.
MOMENT_SCALE = gtsam.Symbol("s", 0).key()
MAGNET_OFFSET = gtsam.Symbol("m", 0).key()


def describe(key: int) -> str:
    """Readable name of a key, e.g. ``'x12'`` (for messages and debugging)."""
    s = gtsam.Symbol(key)
    return f"{chr(s.chr())}{s.index()}"


def _rows(all_keys: np.ndarray, letters: str, wanted: np.ndarray) -> np.ndarray:
    """Rows of ``wanted`` among the keys of ``all_keys`` (sorted) whose symbol letter is in ``letters``.

    Remembered for the last few key sets: an optimiser reads the same keys of
    Values with the same keys at every iteration.
    """
    return _rows_of(all_keys.tobytes(), letters, wanted.tobytes())


@functools.lru_cache(maxsize=32)
def _rows_of(all_bytes: bytes, letters: str, wanted_bytes: bytes) -> np.ndarray:
    all_keys, wanted = np.frombuffer(all_bytes, dtype=np.uint64), np.frombuffer(wanted_bytes, dtype=np.uint64)
    chars = (all_keys >> np.uint64(56)).astype(np.uint8)
    own = all_keys[np.isin(chars, np.frombuffer(letters.encode(), dtype=np.uint8))]
    rows = np.searchsorted(own, wanted)
    if wanted.size and (own.size == 0 or not np.all(own[np.minimum(rows, own.size - 1)] == wanted)):
        raise KeyError("keys missing from the Values")
    rows.setflags(write=False)  # shared by every caller with these keys
    return rows


def read_poses(values: gtsam.Values, pose_keys) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3) and translations (n, 3) of the Pose3 variables ``pose_keys``, in one read.

    Every Pose3 of the smoother is a trunk or hand pose; ``gtsam.utilities.extractPose3``
    returns them all in key order (rotation row-major, then translation).
    """
    wanted = np.asarray(pose_keys, dtype=np.uint64)
    rows = _rows(np.array(values.keys(), dtype=np.uint64), "xh", wanted)
    P = gtsam.utilities.extractPose3(values)[rows]
    return P[:, :9].reshape(-1, 3, 3), P[:, 9:]


def read_vectors(values: gtsam.Values, letter: str, vector_keys) -> np.ndarray:
    """The vector variables ``vector_keys`` (all of symbol ``letter``, one dimension), (n, d), in one read."""
    wanted = np.asarray(vector_keys, dtype=np.uint64)
    rows = _rows(np.array(values.keys(), dtype=np.uint64), letter, wanted)
    return gtsam.utilities.extractVectors(values, letter)[rows]
