"""A service's settings, typed as ``TrainConfig`` is: one field, one doc, one environment variable, one flag.

A settings class is a dataclass whose every field is a ``setting(default, doc, env=..., ...)``:
``add_flags(parser, cls)`` gives it a ``--kebab-case`` flag whose default is the environment
variable when it is set (a flag wins over both) and whose help is the doc; ``from_args(cls, args)``
is the instance, with every bound checked, naming the flag. A class may add a ``check()`` method
for what involves several fields.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from typing import Any

from control.process import env_default


def setting(default: Any, doc: str, *, env: str | None = None, low: float | None = None,
            high: float | None = None, open_low: bool = False, choices: tuple | None = None) -> Any:
    """A settings field: ``default``, its one-line ``doc``, the variable ``env`` that can set it, and
    bounds (``low`` <= value, ``<`` with ``open_low``; value <= ``high``) or ``choices``."""
    return dataclasses.field(default=default, metadata={"doc": doc, "env": env, "low": low, "high": high,
                                                        "open_low": open_low, "choices": choices})


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(hint) -> tuple[type, bool]:
    """``(int, False)`` for ``int``, ``(float, True)`` for ``float | None``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return inner, True
    return hint, False


def _parse(kind: type, optional: bool):
    def convert(text: str):
        if optional and str(text).strip().lower() in ("", "none"):
            return None
        return kind(text)
    convert.__name__ = kind.__name__  # argparse names it in "invalid int value"
    return convert


def _env_bool(value) -> bool:
    if isinstance(value, bool):
        return value
    return str(value).strip().lower() in ("1", "true", "yes", "on")


def add_flags(parser: argparse.ArgumentParser, cls) -> argparse.ArgumentParser:
    """One flag per field of the settings class ``cls`` (see the module docstring)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        kind, optional = _base_type(hints[f.name])
        default = env_default(meta["env"], f.default) if meta["env"] else f.default
        shown = "none" if f.default is None else f.default
        where = f"env {meta['env']}; " if meta["env"] else ""
        help_text = f"{meta['doc']} ({where}default: {shown})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": f.name, "help": help_text}
        if kind is bool:
            kwargs.update(action=argparse.BooleanOptionalAction, default=_env_bool(default))
        else:
            kwargs.update(type=_parse(kind, optional), default=default, metavar=kind.__name__.upper())
            if meta["choices"]:
                kwargs["choices"] = meta["choices"]
        parser.add_argument(flag(f.name), **kwargs)
    return parser


def from_args(cls, args: argparse.Namespace):
    """The settings of ``cls`` from parsed flags, every bound checked (ValueError naming the flag)."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)}
    settings = cls(**values)
    for f in dataclasses.fields(cls):
        _check_bounds(f, getattr(settings, f.name))
    check = getattr(settings, "check", None)
    if check is not None:
        check()
    return settings


def _check_bounds(f: dataclasses.Field, value) -> None:
    meta = f.metadata
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return
    low, high, open_low = meta["low"], meta["high"], meta["open_low"]
    bad = (not math.isfinite(value)) or (low is not None and (value <= low if open_low else value < low)) or \
        (high is not None and value > high)
    if not bad:
        return
    if low is not None and high is not None:
        want = f"in {'(' if open_low else '['}{low:g}, {high:g}]"
    elif low is not None:
        want = f"above {low:g}" if open_low else f"at least {low:g}"
    else:
        want = f"at most {high:g}"
    raise ValueError(f"{flag(f.name)} must be {want}, got {value}")


def as_dict(settings) -> dict[str, Any]:
    return dataclasses.asdict(settings)
