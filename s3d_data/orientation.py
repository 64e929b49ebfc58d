"""Orientation files: for models of a mesh source, the rotation from their
files' coordinates into the object frame (CONVENTIONS: y up, front -z), or
the reason a model is left out.  This module reads, checks and writes them;
:mod:`s3d_data.sources` finds one beside a source (or where the spec says)
and the loader applies it; ``s3d-data orient`` proposes one (:mod:`s3d_data.orient`).

The format (TOML; docs/SOURCES.md)::

    format = "s3d-orientation/1"

    [models.m1157]            # a model id of the source
    up = "+z"                 # the file's direction that points up
    front = "-x"              # the file's direction of the object's front

    [models.D00172]
    up = [0.12, 0.97, -0.21]  # directions may be any vectors (normalised here)
    front = [0.5, -0.2, -0.84]

    [models.D00321]
    rotation = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]   # x_object = rotation @ x_file

    [models.D00999]
    skip = "torn in two; no up axis"   # left out (rejected with this reason)

An entry holds ``up`` and ``front``, or ``rotation``, or ``skip``; any entry
may carry a ``note`` (free text, not used).  ``front`` must be within 2
degrees of perpendicular to ``up`` (it is then made exactly so); a
rotation must be orthonormal to 1e-3 and proper (a mirror is refused: the
object frame is right-handed).  Models the file does not name keep their
source's default rotation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .settings import SettingsError, read_toml

FILE_NAME = "orientation.toml"
"""The orientation file found in a source's folder when the spec names none."""
FORMAT = "s3d-orientation/1"
_ENTRY_KEYS = ("up", "front", "rotation", "skip", "note")
_AXES = {f"{s}{a}": (1.0 if s == "+" else -1.0) * np.eye(3)[i]
         for i, a in enumerate("xyz") for s in "+-"}
_PERPENDICULAR_DEG = 2.0
_ORTHONORMAL = 1e-3


class OrientationError(SettingsError):
    """An orientation file that cannot be used; the message names the file,
    the entry's key and the reason."""


@dataclass(frozen=True)
class Orientation:
    """One model's entry of an orientation file."""

    rotation: tuple | None
    """(3, 3) nested tuples, ``x_object = rotation @ x_file``; None when skipped."""
    skip: str | None
    """Why the model is left out, or None."""
    origin: str
    """Where it comes from, for meta.json: ``<file> [models.<id>] (up +z, front -x)``."""

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 rotation."""
        return np.array(self.rotation, dtype=np.float64)


def rotation_from_axes(up, front) -> np.ndarray:
    """(3, 3) rotation taking the file direction ``up`` to +y and ``front``
    to -z: its rows are the object's x, y, z axes in file coordinates.
    up, front: (3,) perpendicular directions (any length)."""
    y = np.asarray(up, dtype=np.float64)
    y = y / np.linalg.norm(y)
    f = np.asarray(front, dtype=np.float64)
    f = f - y * (f @ y)
    z = -f / np.linalg.norm(f)
    return np.stack([np.cross(y, z), y, z])


def direction_text(v) -> str:
    """"+x" ... "-z" for an axis direction, else the unit vector's 4-decimal list."""
    v = np.asarray(v, dtype=np.float64)
    v = v / np.linalg.norm(v)
    for name, axis in _AXES.items():
        if np.abs(v - axis).max() < 1e-6:
            return name
    return "[" + ", ".join(f"{x:.4f}" for x in v) + "]"


def _direction(value, where: str) -> np.ndarray:
    if isinstance(value, str):
        if value.strip().lower() in _AXES:
            return _AXES[value.strip().lower()]
        raise OrientationError(f"{where} = {value!r}: expected one of "
                               f"{', '.join(_AXES)} or three numbers")
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise OrientationError(f"{where} = {value!r}: expected one of {', '.join(_AXES)} "
                               "or three numbers")
    v = np.array(value, dtype=np.float64)
    if not np.isfinite(v).all() or np.linalg.norm(v) < 1e-9:
        raise OrientationError(f"{where} = {value!r}: not a direction (zero or not finite)")
    return v / np.linalg.norm(v)


def _rotation(value, where: str) -> np.ndarray:
    ok = (isinstance(value, list) and len(value) == 3
          and all(isinstance(r, list) and len(r) == 3 for r in value)
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for r in value for x in r))
    if not ok:
        raise OrientationError(f"{where}: expected three rows of three numbers")
    R = np.array(value, dtype=np.float64)
    if not np.isfinite(R).all():
        raise OrientationError(f"{where}: numbers must be finite")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > _ORTHONORMAL:
        raise OrientationError(f"{where}: not a rotation (rows not orthonormal: "
                               f"|R R^T - I| = {err:.2g} > {_ORTHONORMAL:g})")
    if np.linalg.det(R) < 0:
        raise OrientationError(f"{where}: a mirror (determinant -1), not a rotation; the "
                               "object frame is right-handed")
    u, _, vt = np.linalg.svd(R)  # the nearest exact rotation
    return u @ vt


def parse_entry(mid: str, entry, origin: str) -> Orientation:
    """The :class:`Orientation` of one ``[models.<mid>]`` table; errors
    name ``origin`` (the file) and the key."""
    where = f"{origin}: [models.{mid}]"
    if not isinstance(entry, dict):
        raise OrientationError(f"{where}: expected a table (up, front / rotation / skip)")
    unknown = sorted(set(entry) - set(_ENTRY_KEYS))
    if unknown:
        raise OrientationError(f"{where} {unknown[0]}: unknown key; allowed keys: "
                               f"{', '.join(_ENTRY_KEYS)}")
    if "note" in entry and not isinstance(entry["note"], str):
        raise OrientationError(f"{where} note: expected a string")
    kinds = set(entry) - {"note"}
    if kinds in ({"up"}, {"front"}):
        other = "front" if kinds == {"up"} else "up"
        raise OrientationError(f"{where}: {kinds.pop()} needs {other} (both are file directions)")
    if kinds not in ({"up", "front"}, {"rotation"}, {"skip"}):
        raise OrientationError(f"{where}: give up and front, or rotation, or skip "
                               f"(found {', '.join(sorted(kinds)) or 'none'})")
    if "skip" in entry:
        reason = entry["skip"]
        if not isinstance(reason, str) or not reason.strip():
            raise OrientationError(f"{where} skip: expected the reason, a non-empty string")
        return Orientation(None, " ".join(reason.split()), f"{origin} [models.{mid}]")
    if "rotation" in entry:
        R = _rotation(entry["rotation"], f"{where} rotation")
        return Orientation(_tuples(R), None, f"{origin} [models.{mid}] (rotation)")
    up = _direction(entry["up"], f"{where} up")
    front = _direction(entry["front"], f"{where} front")
    angle = float(np.degrees(np.arccos(np.clip(abs(up @ front), 0.0, 1.0))))
    if angle < 90.0 - _PERPENDICULAR_DEG:
        raise OrientationError(f"{where} front: {angle:.1f} degrees from up; front must be "
                               f"perpendicular to up (within {_PERPENDICULAR_DEG:g} degrees)")
    R = rotation_from_axes(up, front)
    summary = f"up {direction_text(up)}, front {direction_text(front)}"
    return Orientation(_tuples(R), None, f"{origin} [models.{mid}] ({summary})")


def _tuples(R) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in R)


def read_orientation(path) -> dict:
    """{model id: :class:`Orientation`} of the orientation file at ``path``;
    raises :class:`OrientationError` naming the file, the key and what is wrong."""
    path = Path(path)
    data = read_toml(path, OrientationError, "orientation")
    unknown = sorted(set(data) - {"format", "models"})
    if unknown:
        raise OrientationError(f"{path}: {unknown[0]}: unknown key; allowed keys: format, models")
    if data.get("format", FORMAT) != FORMAT:
        raise OrientationError(f"{path}: format = {data['format']!r}; this version reads "
                               f"{FORMAT!r}")
    models = data.get("models")
    if not isinstance(models, dict):
        raise OrientationError(f"{path}: no [models.<id>] tables")
    return {mid: parse_entry(mid, entry, str(path)) for mid, entry in models.items()}


def entry_lines(mid: str, up=None, front=None, skip=None, note=None) -> list:
    """TOML lines of one entry (up and front as (3,) directions, or skip)."""
    lines = [f"[models.{mid}]"]
    if note:
        lines.append(f"note = {_quote(note)}")
    if skip is not None:
        lines.append(f"skip = {_quote(skip)}")
    else:
        for key, v in (("up", up), ("front", front)):
            text = direction_text(v)
            lines.append(f"{key} = {_quote(text) if text[0] in '+-' else text}")
    return lines


def _quote(text: str) -> str:
    return '"' + str(text).replace("\\", "\\\\").replace('"', '\\"') + '"'


def orientation_text(entries, header=()) -> str:
    """The text of an orientation file: ``header`` comment lines, the
    format line, then each entry (lists of lines, :func:`entry_lines`)."""
    lines = [f"# {h}" if h else "#" for h in header]
    lines += [f"format = {_quote(FORMAT)}", ""]
    for entry in entries:
        lines += [*entry, ""]
    return "\n".join(lines)
