"""Scenarios: the teams, their starting layout, the map and the episode settings of one combat.

The paper's combats are TOML files in ``combat/scenarios/``; a user adds one by writing a file
in the same format and passing its path wherever a scenario name is accepted. Every field is
checked on load, and a bad one is reported by its dotted path and the reason.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from combat.units import TYPE_NAMES, UNIT_TYPES

#: The scripted policies a team may play (``combat.policies.POLICIES``, which the engine's policies
#: module checks against this list: it imports the engine, which imports this module).
POLICY_NAMES = ("builtin", "weakest", "closest", "hit_and_run", "hold")

FORMATIONS = ("line", "column", "grid")
START_ORDERS = ("attack", "guard")


class ScenarioError(ValueError):
    """A scenario file or name that cannot be used; the message names the field and the reason."""


@dataclass(frozen=True)
class Group:
    """``count`` units of one type placed in a formation around (x, y)."""

    unit: str
    count: int
    x: float
    y: float
    formation: str = "column"
    spacing: float = 24.0
    jitter: float = 0.0  # px: each unit's start is moved by up to this much, per episode


@dataclass(frozen=True)
class Team:
    groups: tuple[Group, ...]
    policy: str = "builtin"  # the scripted policy that plays this side when no agent does
    start: str = "attack"  # "attack": attack-move toward the enemy; "guard": wait until engaged

    @property
    def unit_names(self) -> tuple[str, ...]:
        return tuple(g.unit for g in self.groups for _ in range(g.count))


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    width: float
    height: float
    ours: Team
    enemy: Team
    frame_skip: int = 2
    max_steps: int = 800

    @property
    def unit_names(self) -> tuple[str, ...]:
        """All units of the combat: ours first, then the enemy's."""
        return self.ours.unit_names + self.enemy.unit_names

    @property
    def n_ours(self) -> int:
        return len(self.ours.unit_names)

    @property
    def n_enemy(self) -> int:
        return len(self.enemy.unit_names)


def _builtin_dir():
    return resources.files("combat") / "scenarios"


def builtin_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def load(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario TOML file by path."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or Path(text).suffix:
        path = Path(text)
        if not path.is_file():
            raise ScenarioError(f"scenario file {text!r} does not exist")
        return parse(path.read_text(), source=str(path))
    resource = _builtin_dir() / f"{text}.toml"
    if not resource.is_file():
        raise ScenarioError(
            f"unknown scenario {text!r}; known scenarios: {', '.join(builtin_names())} "
            "(or give the path of a .toml scenario file)"
        )
    return parse(resource.read_text(), source=f"{text}.toml")


def parse(text: str, source: str = "<string>") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario file {source}: not valid TOML: {err}") from None
    return _Reader(source).scenario(data)


class _Reader:
    """Turns parsed TOML into a Scenario, reporting the first bad field by its dotted path."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, path: str, reason: str):
        raise ScenarioError(f"scenario file {self.source}: field {path!r}: {reason}")

    def table(self, data, path: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
        if not isinstance(data, dict):
            self.fail(path, f"must be a table, got {type(data).__name__}")
        for key in data:
            if key not in allowed:
                self.fail(f"{path}.{key}" if path else key, f"unknown field; allowed: {', '.join(sorted(allowed))}")
        for key in sorted(required):
            if key not in data:
                self.fail(f"{path}.{key}" if path else key, "is required")
        return data

    def number(self, data: dict, key: str, path: str, default=None, low=-math.inf, high=math.inf) -> float:
        value = data.get(key, default)
        where = f"{path}.{key}" if path else key
        if value is None:
            self.fail(where, "is required")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            self.fail(where, f"must be a finite number, got {value!r}")
        if not low <= value <= high:
            self.fail(where, f"must be between {low} and {high}, got {value!r}")
        return float(value)

    def integer(self, data: dict, key: str, path: str, default=None, low=1, high=10_000) -> int:
        value = data.get(key, default)
        where = f"{path}.{key}" if path else key
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(where, f"must be an integer, got {value!r}")
        if not low <= value <= high:
            self.fail(where, f"must be between {low} and {high}, got {value!r}")
        return value

    def choice(self, data: dict, key: str, path: str, choices, default=None) -> str:
        value = data.get(key, default)
        if value not in choices:
            self.fail(f"{path}.{key}", f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def scenario(self, data: dict) -> Scenario:
        self.table(data, "", {"name", "description", "map", "episode", "ours", "enemy"},
                   {"name", "map", "ours", "enemy"})
        if not isinstance(data["name"], str) or not data["name"]:
            self.fail("name", "must be a non-empty string")
        mp = self.table(data["map"], "map", {"width", "height"}, {"width", "height"})
        width = self.number(mp, "width", "map", low=64, high=8192)
        height = self.number(mp, "height", "map", low=64, high=8192)
        ep = self.table(data.get("episode", {}), "episode", {"frame_skip", "max_steps"})
        frame_skip = self.integer(ep, "frame_skip", "episode", default=2, high=64)
        max_steps = self.integer(ep, "max_steps", "episode", default=800, high=100_000)
        ours = self.team(data["ours"], "ours", width, height)
        enemy = self.team(data["enemy"], "enemy", width, height)
        description = data.get("description", "")
        if not isinstance(description, str):
            self.fail("description", "must be a string")
        return Scenario(data["name"], description, width, height, ours, enemy, frame_skip, max_steps)

    def team(self, data, path: str, width: float, height: float) -> Team:
        data = self.table(data, path, {"groups", "policy", "start"}, {"groups"})
        groups = data["groups"]
        if not isinstance(groups, list) or not groups:
            self.fail(f"{path}.groups", "must be a non-empty array of tables ([[" + path + ".groups]])")
        parsed = tuple(self.group(g, f"{path}.groups[{i}]", width, height) for i, g in enumerate(groups))
        policy = self.choice(data, "policy", path, POLICY_NAMES, default="builtin")
        start = self.choice(data, "start", path, START_ORDERS, default="attack")
        return Team(parsed, policy, start)

    def group(self, data, path: str, width: float, height: float) -> Group:
        data = self.table(data, path, {"unit", "count", "x", "y", "formation", "spacing", "jitter"},
                          {"unit", "count", "x", "y"})
        unit = data["unit"]
        if unit not in UNIT_TYPES:
            self.fail(f"{path}.unit", f"unknown unit type {unit!r}; known: {', '.join(TYPE_NAMES)}")
        return Group(
            unit=unit,
            count=self.integer(data, "count", path, high=200),
            x=self.number(data, "x", path, low=0, high=width),
            y=self.number(data, "y", path, low=0, high=height),
            formation=self.choice(data, "formation", path, FORMATIONS, default="column"),
            spacing=self.number(data, "spacing", path, default=24.0, low=0, high=1024),
            jitter=self.number(data, "jitter", path, default=0.0, low=0, high=1024),
        )
