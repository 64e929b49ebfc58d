"""The settings kit: frozen dataclasses whose fields carry their allowed
values and a docstring, built from TOML or plain data with every value
checked, and written back as plain data or TOML.

Both packages declare their settings with it: the render specs
(:mod:`s3d_data.specs`) and the training configurations
(:mod:`s3d_model.config`).  A settings class is a frozen dataclass deriving
from :class:`Settings`; a scalar or list field is declared with
:func:`setting` (default, range, choices, list length) and followed by its
docstring; a table (``[camera]``) is a field declared with :func:`table`.
Loading refuses unknown keys, wrong types and values out of range with the
class's ``error`` naming the key and what is allowed; a class's
:meth:`Settings.check` holds the rules that involve several fields.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import MISSING, field
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


class SettingsError(ValueError):
    """Settings that cannot be used; the message says where and why."""


def setting(default=MISSING, lo=None, hi=None, choices=None, length=None, kind=float):
    """A dataclass field and its allowed values: ``lo <= value <= hi``,
    one of ``choices``; a list default makes a list field (stored as a
    tuple) of ``length`` = (min, max) items (default: as many as the
    default has), each checked against the range.  Without a default the
    field is required (a fact with no sensible default, such as a run's
    camera): loading refuses data without it; ``kind`` is then its type."""
    meta = {"range": (lo, hi), "choices": choices, "length": length, "kind": kind}
    if default is MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def table(cls):
    """A field holding the settings table ``cls`` (its defaults unless given)."""
    return field(default_factory=cls, metadata={"table": cls})


def _table_class(fld: dataclasses.Field):
    return fld.metadata.get("table")


def _required(fld: dataclasses.Field) -> bool:
    """A field without a default, or a table of a class with one."""
    sub = _table_class(fld)
    if sub is not None:
        return any(_required(f) for f in dataclasses.fields(sub))
    return fld.default is MISSING and fld.default_factory is MISSING


def plain(obj):
    """Nested dicts, lists and tuples as plain dicts and lists (for TOML, JSON)."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    return obj


# --------------------------------------------------------------------------- checks

def check_scalar(key: str, value: Any, default: Any, meta: dict, error):
    """``value`` checked against the type of ``default`` and the allowed
    values in ``meta``; returns it (an int given for a float becomes a
    float).  Raises ``error`` naming ``key``."""
    lo, hi = meta.get("range", (None, None))
    choices = meta.get("choices")
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            ok = math.isfinite(value)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise error(f"{key} = {value!r}: expected {type(default).__name__}")
    if choices is not None and value not in choices:
        raise error(f"{key} = {value!r}: allowed values are {', '.join(map(repr, choices))}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        name = key.rsplit("] ", 1)[-1]
        raise error(f"{key} = {value!r} is out of range; allowed {lo} <= {name} <= {hi}")
    return value


def _check_value(key: str, value: Any, fld: dataclasses.Field, error):
    default, meta = fld.default, fld.metadata
    if default is MISSING:  # a required field: its kind stands for the default's type
        default = meta["kind"]()
    if not isinstance(default, tuple):
        return check_scalar(key, value, default, meta, error)
    lo_n, hi_n = meta.get("length") or (len(default), len(default))
    if not isinstance(value, (list, tuple)) or not lo_n <= len(value) <= hi_n:
        n = f"{lo_n}" if lo_n == hi_n else f"{lo_n} to {hi_n}"
        raise error(f"{key} = {value!r}: expected a list of {n} numbers")
    return tuple(check_scalar(f"{key}[{i}]", v, default[0], meta, error)
                 for i, v in enumerate(value))


def _values(cls, data, where: str, current=None) -> dict:
    """Checked constructor arguments of ``cls`` from plain ``data`` (tables
    built recursively; with ``current``, a table given as a dict changes
    only its keys of the current table)."""
    error = cls.error
    if not isinstance(data, dict):
        raise error(f"{where.strip() or cls.__name__}: expected a table, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise error(f"{where}{unknown[0]}: unknown key; allowed keys: {', '.join(fields)}")
    if current is None:
        missing = [n for n, f in fields.items() if n not in data and _required(f)]
        if missing:
            raise error(f"{where}{missing[0]}: missing (it has no default)")
    out = {}
    for name, value in data.items():
        sub = _table_class(fields[name])
        if sub is None:
            out[name] = _check_value(f"{where}{name}", value, fields[name], error)
        elif isinstance(value, sub):
            out[name] = value
        elif current is None:
            out[name] = sub(**_values(sub, value, f"[{name}] "))
        else:
            base = getattr(current, name)
            out[name] = dataclasses.replace(base, **_values(sub, value, f"[{name}] ", base))
    return out


# --------------------------------------------------------------------------- the base class

class Settings:
    """Base of settings classes (frozen dataclasses of :func:`setting` and
    :func:`table` fields)."""

    error = SettingsError
    """The exception raised for bad values (a subclass of SettingsError)."""

    def check(self) -> None:
        """The rules that involve several fields; raises ``self.error``."""

    @classmethod
    def from_dict(cls, data: dict, origin: str = "<settings>"):
        """An instance from nested plain data, every value and rule checked;
        errors are prefixed with ``origin`` (a file name, a preset)."""
        try:
            obj = cls(**_values(cls, data, ""))
            obj._check_all()
        except cls.error as e:
            raise cls.error(f"{origin}: {e}") from None
        return obj

    @classmethod
    def load(cls, path, what: str = "settings"):
        """An instance from a TOML file (errors name the file; ``what`` names
        the kind of file in them: "spec", "config")."""
        return cls.from_dict(read_toml(path, cls.error, what), origin=str(path))

    def replace(self, **changes):
        """A copy with fields changed, each value checked as when loading
        (a table given as a dict changes only its keys), then the rules."""
        obj = dataclasses.replace(self, **_values(type(self), changes, "", self))
        obj._check_all()
        return obj

    def _check_all(self):
        for f in dataclasses.fields(self):
            if _table_class(f) is not None:
                getattr(self, f.name)._check_all()
        self.check()

    def to_dict(self) -> dict:
        """Nested plain data (lists for tuples), as :meth:`from_dict` reads it."""
        return plain(dataclasses.asdict(self))

    def digest(self) -> str:
        """sha256 of the canonical JSON form, to tell settings apart."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()

    def to_toml(self, header: dict | None = None) -> str:
        """TOML text of every field, tables last, that :meth:`load` reads back.

        header: provenance written as a last ``[run]`` table (its dict values
        as ``[run.<key>]`` tables; None values left out), which a loader
        drops with :func:`without_provenance` (:meth:`load` refuses it, as
        any unknown key).
        """
        d = self.to_dict()
        tables = [f.name for f in dataclasses.fields(self) if _table_class(f) is not None]
        lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if k not in tables]
        for name in tables:
            lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in d[name].items()]
        if header:
            lines += ["", f"[{RUN_TABLE}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in header.items()
                      if not isinstance(v, dict) and v is not None]
            for k, v in header.items():
                if isinstance(v, dict):
                    lines += ["", f"[{RUN_TABLE}.{k}]"]
                    lines += [f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items()
                              if vv is not None]
        return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- TOML

RUN_TABLE = "run"
"""The provenance table :meth:`Settings.to_toml` writes last."""


def without_provenance(data):
    """``data`` without its ``[run]`` table."""
    return {k: v for k, v in data.items() if k != RUN_TABLE} if isinstance(data, dict) else data


def read_toml(path, error, what: str = "settings") -> dict:
    """The tables of a TOML file; ``error`` naming the file for a missing or
    unreadable file or bad TOML."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML ({e})") from None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)
