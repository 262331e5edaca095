"""Reading keyframes: CSV (`t,w,x,y,z` or `t,x,y,z,w`) and BVH motion capture.

NumPy only, so that a malformed file is reported before JAX starts. Every
problem raises `KeyframeError` (a `ValueError`) naming the file, the line and
what is wrong.

BVH (Biovision hierarchy): the rotation channels of a joint, e.g. `Zrotation
Xrotation Yrotation`, are applied in the listed order about the joint's own
(moving) axes: the intrinsic sequence Z-X-Y, `R = Rz(a) Rx(b) Ry(c)`, angles in
degrees. Position channels are read past and ignored (quatjax fits
orientations).
"""

from __future__ import annotations

import dataclasses
import math
import os
from importlib import resources

import numpy as np

__all__ = [
    "BVH",
    "KeyframeError",
    "Keyframes",
    "example_path",
    "read_bvh",
    "read_csv",
    "read_keyframes",
]


class KeyframeError(ValueError):
    """A keyframe file is malformed; the message names the file and the line."""

    def __init__(self, path: str | os.PathLike, line: int | None, problem: str):
        self.path, self.line, self.problem = os.fspath(path), line, problem
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")


@dataclasses.dataclass(frozen=True)
class Keyframes:
    """Key times `(n,)` and unit quaternions `(n, 4)` (scalar first) read from a CSV file."""

    times: np.ndarray
    keys: np.ndarray
    path: str


@dataclasses.dataclass(frozen=True)
class BVH:
    """The rotations of a BVH clip.

    `joints`: joint names with rotation channels, in file order; `sequences`:
    their intrinsic Euler sequences (e.g. `"ZXY"`); `quaternions`:
    `(frames, joints, 4)` unit quaternions (scalar first) of each joint relative
    to its parent; `frame_time` in seconds.
    """

    joints: tuple[str, ...]
    sequences: tuple[str, ...]
    quaternions: np.ndarray
    frame_time: float
    path: str

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.quaternions.shape[0]) * self.frame_time

    def joint(self, name: str) -> np.ndarray:
        """`(frames, 4)` quaternions of joint `name`."""
        if name not in self.joints:
            raise KeyframeError(
                self.path,
                None,
                f"unknown joint {name!r}; the file has {', '.join(self.joints)}",
            )
        return self.quaternions[:, self.joints.index(name)]


def example_path(name: str = "example.csv") -> str:
    """Path of a data file bundled with quatjax.

    `"example.csv"`: eight keyframes of a tumbling body;
    `"mocap/mocapbank_clip.bvh"` (455 frames, 19 joints) and
    `"mocap/mixamo_clip.bvh"` (69 frames, 52 joints): real motion capture, MIT
    licence (`mocap/LICENSE`).
    """
    path = resources.files("quatjax") / "data" / name
    if not path.is_file():
        raise FileNotFoundError(f"quatjax bundles no data file {name!r}.")
    return str(path)


def _open_lines(path) -> list[str]:
    try:
        # utf-8-sig: a byte-order mark (spreadsheets' "CSV UTF-8" writes one) is not
        # part of the header; files without one read as plain UTF-8
        with open(path, encoding="utf-8-sig") as f:
            return f.read().splitlines()
    except FileNotFoundError:
        raise KeyframeError(path, None, "no such file") from None
    except IsADirectoryError:
        raise KeyframeError(path, None, "is a directory, not a keyframe file") from None
    except UnicodeDecodeError:
        raise KeyframeError(path, None, "not a text file (UTF-8 expected)") from None


def _number(path, line: int, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise KeyframeError(path, line, f"{what}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise KeyframeError(path, line, f"{what}: {text.strip()!r} is not finite")
    return value


_COLUMNS = {("t", "w", "x", "y", "z"): (1, 2, 3, 4), ("t", "x", "y", "z", "w"): (4, 1, 2, 3)}


def read_csv(path: str | os.PathLike) -> Keyframes:
    """Keyframes from a CSV file with a header `t,w,x,y,z` or `t,x,y,z,w`.

    Lines starting with `#` and blank lines are skipped. Times must be strictly
    increasing; quaternions must be non-zero (they are normalised). At least two
    keyframes.
    """
    lines = _open_lines(path)
    rows = [(i + 1, s) for i, s in enumerate(lines) if s.strip() and not s.lstrip().startswith("#")]
    if not rows:
        raise KeyframeError(path, None, "empty file: expected a header t,w,x,y,z")
    header_line, header = rows[0]
    names = tuple(c.strip().lower() for c in header.split(","))
    if names not in _COLUMNS:
        raise KeyframeError(
            path, header_line, f"header {header.strip()!r}: expected t,w,x,y,z or t,x,y,z,w"
        )
    order = _COLUMNS[names]
    times, keys = [], []
    for line, text in rows[1:]:
        cells = text.split(",")
        if len(cells) != 5:
            raise KeyframeError(
                path, line, f"expected 5 columns ({header.strip()}), got {len(cells)}"
            )
        values = [_number(path, line, c, f"column {names[k]!r}") for k, c in enumerate(cells)]
        q = np.array([values[k] for k in order])
        norm = float(np.linalg.norm(q))
        if norm == 0.0:
            raise KeyframeError(path, line, "zero quaternion (w = x = y = z = 0)")
        if times and values[0] <= times[-1]:
            how = "repeated" if values[0] == times[-1] else "decreasing"
            raise KeyframeError(
                path, line, f"time {values[0]:g} is {how}: times must be strictly increasing"
            )
        times.append(values[0])
        keys.append(q / norm)
    if len(times) < 2:
        raise KeyframeError(path, None, f"at least 2 keyframes are needed, got {len(times)}")
    return Keyframes(np.asarray(times), np.asarray(keys), os.fspath(path))


def _axis_quaternion(axis: str, angle: np.ndarray) -> np.ndarray:
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(angle / 2)
    q[..., 1 + "XYZ".index(axis)] = np.sin(angle / 2)
    return q


def _hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def _euler_intrinsic(seq: str, degrees: np.ndarray) -> np.ndarray:
    """Quaternions of intrinsic rotations `seq` (e.g. "ZXY"), angles `(..., 3)` in degrees."""
    rad = np.radians(degrees)
    q = _axis_quaternion(seq[0], rad[..., 0])
    for k in (1, 2):
        q = _hamilton(q, _axis_quaternion(seq[k], rad[..., k]))
    return q


def read_bvh(path: str | os.PathLike) -> BVH:
    """The joint rotations of a BVH file (see the module docstring for the convention)."""
    lines = _open_lines(path)
    joints, sequences, columns = [], [], []  # columns: the 3 rotation channel indices
    n_channels = 0
    i = 0
    stack = 0
    current = None
    while i < len(lines):
        words = lines[i].split()
        i += 1
        if not words:
            continue
        head = words[0].upper()
        if head in ("ROOT", "JOINT"):
            if len(words) < 2:
                raise KeyframeError(path, i, f"{words[0]} without a name")
            current = words[1]
        elif head == "END":
            current = None
        elif head == "{":
            stack += 1
        elif head == "}":
            stack -= 1
        elif head == "CHANNELS":
            try:
                count = int(words[1])
            except (IndexError, ValueError):
                raise KeyframeError(path, i, "CHANNELS needs a count") from None
            names = words[2:]
            if len(names) != count:
                raise KeyframeError(path, i, f"CHANNELS {count} lists {len(names)} channels")
            rot = [k for k, c in enumerate(names) if c.lower().endswith("rotation")]
            if rot:
                if len(rot) != 3 or current is None:
                    raise KeyframeError(path, i, "expected 3 rotation channels per joint")
                sequences.append("".join(names[k][0].upper() for k in rot))
                joints.append(current)
                columns.append([n_channels + k for k in rot])
            n_channels += count
        elif head == "MOTION":
            break
    else:
        raise KeyframeError(path, None, "no MOTION section: not a BVH file")
    if stack != 0:
        raise KeyframeError(path, i, "unbalanced braces in HIERARCHY")
    if not joints:
        raise KeyframeError(path, None, "no joint has rotation channels")
    frames = frame_time = None
    while i < len(lines) and (frames is None or frame_time is None):
        text = lines[i].strip()
        i += 1
        if text.lower().startswith("frames:"):
            frames = int(_number(path, i, text.split(":", 1)[1], "Frames"))
        elif text.lower().startswith("frame time:"):
            frame_time = _number(path, i, text.split(":", 1)[1], "Frame Time")
        elif text:
            raise KeyframeError(path, i, f"expected 'Frames:' and 'Frame Time:', got {text!r}")
    if frames is None or frame_time is None:
        raise KeyframeError(path, None, "MOTION section lacks 'Frames:' or 'Frame Time:'")
    if frame_time <= 0:
        raise KeyframeError(path, i, f"Frame Time must be positive, got {frame_time:g}")
    data = []
    for line in range(i, len(lines)):
        cells = lines[line].split()
        if not cells:
            continue
        if len(cells) != n_channels:
            raise KeyframeError(
                path, line + 1, f"expected {n_channels} channel values, got {len(cells)}"
            )
        data.append([_number(path, line + 1, c, "channel value") for c in cells])
    if len(data) != frames:
        raise KeyframeError(path, None, f"header says {frames} frames, found {len(data)}")
    if frames < 2:
        raise KeyframeError(path, None, f"at least 2 frames are needed, got {frames}")
    data = np.asarray(data)
    quats = np.stack(
        [
            _euler_intrinsic(seq, data[:, cols])
            for seq, cols in zip(sequences, columns, strict=True)
        ],
        axis=1,
    )
    return BVH(tuple(joints), tuple(sequences), quats, frame_time, os.fspath(path))


def read_keyframes(path: str | os.PathLike, joint: str | None = None):
    """`(times, keys, names)` from a CSV or BVH file: `keys` is `(joints, n, 4)`.

    CSV files give one curve named after the file; BVH files give every joint,
    or only `joint`.
    """
    if os.fspath(path).lower().endswith(".bvh"):
        clip = read_bvh(path)
        if joint is None:
            return clip.times, np.moveaxis(clip.quaternions, 1, 0), clip.joints
        return clip.times, clip.joint(joint)[None], (joint,)
    if joint is not None:
        raise KeyframeError(path, None, "--joint applies to BVH files only")
    k = read_csv(path)
    return k.times, k.keys[None], (os.path.splitext(os.path.basename(k.path))[0],)
