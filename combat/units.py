"""Brood War unit types as data: adding a unit type is adding a row to ``UNIT_TYPES``.

Sources (abbreviated in the ``source`` column of each row):
  [bwapi]  BWAPI ``UnitType.cpp`` / ``WeaponType.cpp`` (hit points, shields, armour, size, speed,
           weapon damage, cooldown, range, bounding box, sight range), as gathered in
           ``shared/reference/broodwar-units.md``.
  [openbw] The OpenBW engine ``bwgame.h`` (cooldown jitter, Mutalisk bounce, splash radii,
           damage order).
  [liq]    Liquipedia's Brood War unit pages (Dragoon speed, siege transition).
  [chosen] Not in any public source we had; chosen by us and stated here (acquisition ranges
           follow BWAPI's "seek range" in spirit: a little beyond the weapon for ranged units).

Units of measure: pixels (32 px = 1 tile), pixels per frame, frames (23.81 frames per second on
"Fastest").
"""

from __future__ import annotations

from dataclasses import dataclass, field

SMALL, MEDIUM, LARGE = 0, 1, 2
NORMAL, EXPLOSIVE, CONCUSSIVE = 0, 1, 2

#: Fraction of the damage that passes the size step, indexed [damage type][target size] [bwapi].
SIZE_MULTIPLIER = (
    (1.0, 1.0, 1.0),  # Normal
    (0.5, 0.75, 1.0),  # Explosive
    (1.0, 0.5, 0.25),  # Concussive
)

FRAMES_PER_SECOND = 1000.0 / 42.0  # "Fastest" game speed: 42 ms per frame [bwapi]
COOLDOWN_JITTER = (-1, 0, 1, 2)  # frames the engine adds to every cooldown it sets [openbw]


@dataclass(frozen=True)
class Weapon:
    """One weapon; ``damage`` is per hit, an attack deals ``hits`` hits."""

    damage: float
    damage_type: int = NORMAL
    cooldown: int = 15
    max_range: float = 128.0
    min_range: float = 0.0
    hits: int = 1
    #: Fractions of the damage dealt to further targets within ``bounce_radius`` (Mutalisk).
    bounce: tuple[float, ...] = ()
    bounce_radius: float = 0.0
    #: Splash: (radius px, fraction) pairs, innermost first; hits every ground unit, own included.
    splash: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class UnitType:
    """One row of the unit table."""

    name: str
    hp: float
    shield: float
    armor: float
    size: int
    speed: float
    width: float
    height: float
    sight: float  # px
    acquire: float  # px: how far the unit AI looks for a target [chosen]
    ground: Weapon | None = None
    air: Weapon | None = None
    is_air: bool = False
    #: Cargo slots this unit needs (0: cannot be loaded); slots it carries (transports).
    cargo_size: int = 0
    cargo_capacity: int = 0
    #: Name of the type this unit turns into when it sieges, and the frames the change takes.
    siege_type: str | None = None
    siege_frames: int = 0
    source: str = ""
    notes: str = field(default="", compare=False)


_MARINE_GUN = Weapon(6, NORMAL, 15, 128)  # Gauss Rifle [bwapi]

UNIT_TYPES: dict[str, UnitType] = {
    u.name: u
    for u in [
        UnitType("marine", 40, 0, 0, SMALL, 4.0, 17, 20, 7 * 32, 160,
                 ground=_MARINE_GUN, air=_MARINE_GUN, source="bwapi; acquire chosen"),
        UnitType("zergling", 35, 0, 0, SMALL, 5.49, 16, 16, 5 * 32, 96,
                 ground=Weapon(5, NORMAL, 8, 15), source="bwapi; acquire chosen"),
        UnitType("super_zergling", 220, 0, 0, SMALL, 3.0, 16, 16, 5 * 32, 96,
                 ground=Weapon(12, NORMAL, 8, 15), source="chosen (map-edited Zergling, see docs/calibration.md)",
                 notes="No public source defines it; chosen so that standing Marines lose and kiting wins."),
        UnitType("wraith", 120, 0, 0, LARGE, 6.67, 38, 30, 7 * 32, 192,
                 ground=Weapon(8, NORMAL, 30, 160), air=Weapon(20, EXPLOSIVE, 22, 160),
                 is_air=True, source="bwapi; acquire chosen"),
        UnitType("mutalisk", 120, 0, 0, SMALL, 6.67, 44, 44, 7 * 32, 128,
                 ground=Weapon(9, NORMAL, 30, 96, bounce=(1 / 3, 1 / 9), bounce_radius=96),
                 air=Weapon(9, NORMAL, 30, 96, bounce=(1 / 3, 1 / 9), bounce_radius=96),
                 is_air=True, source="bwapi; bounce openbw; acquire chosen"),
        UnitType("zealot", 100, 60, 1, SMALL, 4.0, 23, 19, 7 * 32, 96,
                 ground=Weapon(8, NORMAL, 22, 15, hits=2), source="bwapi; acquire chosen"),
        UnitType("dragoon", 100, 80, 1, LARGE, 5.0, 32, 32, 8 * 32, 160,
                 ground=Weapon(20, EXPLOSIVE, 30, 128), air=Weapon(20, EXPLOSIVE, 30, 128),
                 source="bwapi (Liquipedia gives speed 5.25); acquire chosen"),
        UnitType("ultralisk", 400, 0, 1, LARGE, 5.12, 38, 32, 7 * 32, 96,
                 ground=Weapon(20, NORMAL, 15, 25), source="bwapi; acquire chosen"),
        UnitType("dropship", 150, 0, 1, LARGE, 5.47, 49, 37, 8 * 32, 0,
                 is_air=True, cargo_capacity=8, source="bwapi"),
        UnitType("siege_tank", 150, 0, 1, LARGE, 4.0, 32, 32, 10 * 32, 256,
                 ground=Weapon(30, EXPLOSIVE, 37, 224), cargo_size=4,
                 siege_type="siege_tank_sieged", siege_frames=65,
                 source="bwapi; siege time liq (about 2.7 s) ; acquire chosen"),
        UnitType("siege_tank_sieged", 150, 0, 1, LARGE, 0.0, 32, 32, 10 * 32, 384,
                 ground=Weapon(70, EXPLOSIVE, 75, 384, min_range=64,
                              splash=((10, 1.0), (25, 0.5), (40, 0.25))),
                 siege_type="siege_tank", siege_frames=65,
                 source="bwapi; splash openbw; unsiege time liq; acquire chosen"),
    ]
}

TYPE_NAMES: tuple[str, ...] = tuple(UNIT_TYPES)
TYPE_INDEX: dict[str, int] = {name: i for i, name in enumerate(TYPE_NAMES)}


def unit_type(name: str) -> UnitType:
    """The unit type called ``name``; an unknown name lists the known ones."""
    try:
        return UNIT_TYPES[name]
    except KeyError:
        raise KeyError(f"unknown unit type {name!r}; known unit types: {', '.join(TYPE_NAMES)}") from None
