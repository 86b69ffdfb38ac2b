"""Pictures of combats: one frame as a Pillow image, and a ``Recorder`` that turns an episode into a GIF.

A frame shows one combat slot of a ``Combat`` as the map seen from above, one map pixel to
``scale`` image pixels:

- every living unit on the map is its bounding box in its team's colour (ours blue, the enemy
  red) with a letter for its type; air units are outlined ellipses, so the ground under them
  stays readable; a sieged Siege Tank is a diamond, because its weapon and reach change;
- a hit-point bar above each unit, and a shield bar above that for types with shields;
- a line from each unit that fired during the last env step to its target (``Combat.step_shots``);
- units riding in a transport are not drawn; the transport shows ``+n`` riders instead;
- dead units are a faint X where they fell;
- optional aimed points (an agent's continuous action) as small crosses tied to their unit;
- a caption: scenario, env step (when the recorder is told it) and engine frame, and how many
  units of each side are alive;
- a legend along the bottom: which colour is whose, what the lines, crosses, X marks and bars are.

Drawing uses a small fixed set of colours, so the GIF's palette is the same in every frame:
no flicker, and frames that differ little compress well.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from combat.engine import Combat
from combat.units import TYPE_NAMES

Colour = tuple[int, int, int]

BACKGROUND: Colour = (30, 34, 38)
GRID: Colour = (40, 45, 50)  # one line per 32 px tile, so distances can be read off the picture
CAPTION_BAND: Colour = (14, 16, 18)
TEXT: Colour = (240, 240, 240)
BAR_EMPTY: Colour = (70, 20, 20)
#: The hit-point bar's colour by the fraction left: green above a half, yellow above a quarter, else red.
HP_COLOURS: tuple[tuple[float, Colour], ...] = ((0.5, (60, 200, 80)), (0.25, (230, 200, 50)),
                                               (0.0, (230, 60, 50)))
SHIELD: Colour = (90, 190, 255)
AIM: Colour = (250, 230, 90)

#: Per team (0 ours, 1 enemy): body fill, outline and shot line.
TEAM_FILL: tuple[Colour, Colour] = ((60, 120, 230), (215, 60, 55))
TEAM_EDGE: tuple[Colour, Colour] = ((170, 205, 255), (255, 170, 160))
TEAM_SHOT: tuple[Colour, Colour] = ((140, 220, 255), (255, 160, 60))

#: Short labels per unit type, as in the scenario names (5m_vs_5m, 2ds_2t_vs_1u, ...).
GLYPHS = {
    "marine": "M", "zergling": "Z", "super_zergling": "SZ", "wraith": "W", "mutalisk": "Mu",
    "zealot": "Zl", "dragoon": "D", "ultralisk": "U", "dropship": "Ds", "siege_tank": "T",
    "siege_tank_sieged": "T",
}
SIEGED = "siege_tank_sieged"


def _mix(a: Colour, b: Colour, t: float) -> Colour:
    """``a`` moved a fraction ``t`` of the way to ``b``."""
    return tuple(round(x + (y - x) * t) for x, y in zip(a, b, strict=True))


#: Air bodies and dead marks are team colours faded into the background (fixed, not alpha-blended,
#: so they stay in the palette).
AIR_FILL = tuple(_mix(c, BACKGROUND, 0.6) for c in TEAM_FILL)
DEAD = tuple(_mix(c, BACKGROUND, 0.65) for c in TEAM_FILL)


def glyph(type_name: str) -> str:
    """The label drawn on a unit of this type (the first two letters for a type without one)."""
    return GLYPHS.get(type_name, type_name[:2].capitalize())


def render_frame(combat: Combat, index: int = 0, *, scale: float = 1.0, aims: np.ndarray | None = None,
                 step: int | None = None, legend: bool = True) -> Image.Image:
    """Combat slot ``index`` as an RGB image of the map's size times ``scale``.

    ``aims`` is an optional (k, 2) array of aimed map points for units 0..k-1 (ours come first,
    so an agents' array fits); a row of NaN draws no aim. ``step``: the env step, for the caption.
    """
    size = (max(1, round(combat.scenario.width * scale)), max(1, round(combat.scenario.height * scale)))
    image = Image.new("RGB", size, BACKGROUND)
    pen = _Pen(ImageDraw.Draw(image), scale)
    pen.grid(size)
    state = _SlotState(combat, index)
    for u in state.dead:
        pen.dead_mark(state, u)
    for u in state.shown:
        pen.shot(state, u)
    for u in state.shown:
        pen.unit(state, u)
    if aims is not None:
        pen.aims(state, np.asarray(aims, np.float32))
    pen.caption(_caption(combat, index, step))
    if legend:
        pen.legend(size, aims is not None)
    return image


class _SlotState:
    """The arrays of one combat slot that a picture needs, taken out of the batch once."""

    def __init__(self, combat: Combat, index: int):
        t = combat.table
        self.table = t
        self.pos = combat.pos[index]
        self.hp = combat.hp[index]
        self.shield = combat.shield[index]
        self.types = [TYPE_NAMES[i] for i in combat.type_index()[index]]
        self.fired_at = combat.step_shots[index]
        alive, carrier = combat.alive[index], combat.carrier[index]
        self.shown = np.flatnonzero(alive & (carrier < 0))
        self.dead = np.flatnonzero(~alive)
        self.riders = np.bincount(carrier[alive & (carrier >= 0)], minlength=t.n_units)


class _Pen:
    """Draws in map coordinates: every position and length is multiplied by ``scale``."""

    def __init__(self, draw: ImageDraw.ImageDraw, scale: float):
        self.draw = draw
        self.s = scale
        self.thin = max(1, round(scale))

    def xy(self, p) -> tuple[float, float]:
        return float(p[0]) * self.s, float(p[1]) * self.s

    def box(self, centre, half) -> tuple[float, float, float, float]:
        x, y = self.xy(centre)
        hx, hy = float(half[0]) * self.s, float(half[1]) * self.s
        return x - hx, y - hy, x + hx, y + hy

    def grid(self, size) -> None:
        step = 32 * self.s
        if step < 6:  # too dense to help at small scales
            return
        for x in np.arange(step, size[0], step):
            self.draw.line([(x, 0), (x, size[1])], fill=GRID)
        for y in np.arange(step, size[1], step):
            self.draw.line([(0, y), (size[0], y)], fill=GRID)

    def dead_mark(self, st: _SlotState, u: int) -> None:
        x0, y0, x1, y1 = self.box(st.pos[u], st.table.half[u] * 0.6)
        colour = DEAD[st.table.team[u]]
        self.draw.line([(x0, y0), (x1, y1)], fill=colour, width=self.thin)
        self.draw.line([(x0, y1), (x1, y0)], fill=colour, width=self.thin)

    def shot(self, st: _SlotState, u: int) -> None:
        v = int(st.fired_at[u])
        if v < 0:
            return
        colour = TEAM_SHOT[st.table.team[u]]
        self.draw.line([self.xy(st.pos[u]), self.xy(st.pos[v])], fill=colour, width=self.thin)

    def unit(self, st: _SlotState, u: int) -> None:
        t, team, name = st.table, st.table.team[u], st.types[u]
        box = self.box(st.pos[u], t.half[u])
        if name == SIEGED:
            x, y = self.xy(st.pos[u])
            diamond = [(x, box[1]), (box[2], y), (x, box[3]), (box[0], y)]
            self.draw.polygon(diamond, fill=TEAM_FILL[team], outline=TEAM_EDGE[team], width=self.thin)
        elif t.is_air[u]:
            thick = max(1, round(2 * self.s))
            self.draw.ellipse(box, fill=AIR_FILL[team], outline=TEAM_EDGE[team], width=thick)
        else:
            self.draw.rectangle(box, fill=TEAM_FILL[team], outline=TEAM_EDGE[team], width=self.thin)
        self.label(self.xy(st.pos[u]), glyph(name), _label_size(glyph(name), box, self.s))
        self.bars(st, u, box)
        if st.riders[u]:
            self.label((box[2] + 7 * self.s, box[1] + 4 * self.s), f"+{st.riders[u]}", round(10 * self.s))

    def label(self, centre, text: str, size: int) -> None:
        self.draw.text(centre, text, fill=TEXT, font=_font(max(6, size)), anchor="mm")

    def bars(self, st: _SlotState, u: int, box) -> None:
        """Hit points just above the unit, shields above the hit points (as in the game)."""
        t = st.table
        height, gap = max(2.0, 3 * self.s), max(1.0, self.s)
        x0, x1 = box[0], max(box[2], box[0] + 16 * self.s)
        y = box[1] - gap - height
        hp = float(np.clip(st.hp[u] / t.hp[u], 0, 1))
        self._bar(x0, x1, y, height, hp, _hp_colour(hp))
        if t.shield[u] > 0:
            shield = float(np.clip(st.shield[u] / t.shield[u], 0, 1))
            self._bar(x0, x1, y - gap - height, height, shield, SHIELD)

    def _bar(self, x0, x1, y, height, fraction: float, colour: Colour) -> None:
        self.draw.rectangle((x0, y, x1, y + height), fill=BAR_EMPTY)
        if fraction > 0:
            self.draw.rectangle((x0, y, x0 + (x1 - x0) * fraction, y + height), fill=colour)

    def aims(self, st: _SlotState, aims: np.ndarray) -> None:
        arm = 4 * self.s
        for u in st.shown:
            if u >= len(aims) or not np.isfinite(aims[u]).all():
                continue
            x, y = self.xy(aims[u])
            self.draw.line([self.xy(st.pos[u]), (x, y)], fill=AIM, width=1)
            self.draw.line([(x - arm, y), (x + arm, y)], fill=AIM, width=self.thin)
            self.draw.line([(x, y - arm), (x, y + arm)], fill=AIM, width=self.thin)

    def caption(self, text: str) -> None:
        font = _font(max(8, round(12 * min(self.s, 2.0))))
        left, top, right, bottom = self.draw.textbbox((4, 3), text, font=font)
        self.draw.rectangle((0, 0, right + 4, bottom + 3), fill=CAPTION_BAND)
        self.draw.text((4, 3), text, fill=TEXT, font=font)

    def legend(self, size, aims: bool) -> None:
        """One band along the bottom: a swatch and a word for each mark the frame may hold."""
        font = _font(max(8, round(10 * min(self.s, 2.0))))
        h = self.draw.textbbox((0, 0), "Xg", font=font)[3] + 4
        top, x = size[1] - h, 4.0
        self.draw.rectangle((0, top, size[0], size[1]), fill=CAPTION_BAND)
        mid, k = top + h / 2, max(3.0, h / 2 - 2)

        def word(text: str) -> None:
            nonlocal x
            self.draw.text((x, mid), text, fill=TEXT, font=font, anchor="lm")
            x = self.draw.textbbox((x, mid), text, font=font, anchor="lm")[2] + 8

        for team, name in ((0, "ours"), (1, "enemy")):
            self.draw.rectangle((x, mid - k, x + 2 * k, mid + k), fill=TEAM_FILL[team], outline=TEAM_EDGE[team])
            x += 2 * k + 3
            word(name)
        for team in (0, 1):
            self.draw.line([(x, mid + k), (x + 3 * k, mid - k)], fill=TEAM_SHOT[team], width=self.thin)
            x += 3 * k + 2
        word("shot at")
        if aims:
            self.draw.line([(x, mid), (x + 2 * k, mid)], fill=AIM, width=self.thin)
            self.draw.line([(x + k, mid - k), (x + k, mid + k)], fill=AIM, width=self.thin)
            x += 2 * k + 3
            word("aimed point")
        self.draw.line([(x, mid - k), (x + 2 * k, mid + k)], fill=DEAD[0], width=self.thin)
        self.draw.line([(x, mid + k), (x + 2 * k, mid - k)], fill=DEAD[0], width=self.thin)
        x += 2 * k + 3
        word("dead")
        self.draw.rectangle((x, mid - 2, x + 3 * k, mid + 1), fill=HP_COLOURS[0][1])
        x += 3 * k + 3
        word("hit points")
        self.draw.rectangle((x, mid - 2, x + 3 * k, mid + 1), fill=SHIELD)
        x += 3 * k + 3
        word("shields")


def _label_size(text: str, box, scale: float) -> int:
    """A font size at which ``text`` fits inside ``box``, and never larger than 14 map px."""
    width, height = box[2] - box[0], box[3] - box[1]
    return round(min(0.55 * height, 1.1 * width / max(1, len(text)), 14 * scale))


def _hp_colour(fraction: float) -> Colour:
    for threshold, colour in HP_COLOURS:
        if fraction > threshold:
            return colour
    return HP_COLOURS[-1][1]


def _caption(combat: Combat, index: int, step: int | None = None) -> str:
    team, alive = combat.table.team, combat.alive[index]
    ours, theirs = int(alive[team == 0].sum()), int(alive[team == 1].sum())
    when = f"frame {int(combat.frame[index])}" if step is None else f"step {step} (frame {int(combat.frame[index])})"
    return (f"{combat.scenario.name}   {when}   "
            f"ours {ours}/{int((team == 0).sum())}   enemy {theirs}/{int((team == 1).sum())}")


@lru_cache(maxsize=32)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Pillow's bundled font at ``size`` px (cached: loading it is slower than drawing a frame)."""
    return ImageFont.load_default(size=size)


# ------------------------------------------------------------------------------------------ recording
def _palette_image() -> Image.Image:
    """A "P" image whose palette holds every colour the frames use, plus greys for text edges."""
    colours = [BACKGROUND, GRID, CAPTION_BAND, TEXT, BAR_EMPTY, SHIELD, AIM, *(c for _, c in HP_COLOURS),
               *TEAM_FILL, *TEAM_EDGE, *TEAM_SHOT, *AIR_FILL, *DEAD]
    colours += [_mix(BACKGROUND, TEXT, k / 8) for k in range(1, 8)]
    colours += [_mix(f, TEXT, k / 4) for f in TEAM_FILL + AIR_FILL for k in range(1, 4)]
    flat = [v for c in dict.fromkeys(colours) for v in c]
    pal = Image.new("P", (1, 1))
    pal.putpalette(flat + flat[:3] * (256 - len(flat) // 3))
    return pal


_PALETTE = _palette_image()


def to_palette(image: Image.Image) -> Image.Image:
    """``image`` in the recorder's fixed palette (a third of RGB's memory; the same colours every frame)."""
    return image.quantize(palette=_PALETTE, dither=Image.Dither.NONE)


class Recorder:
    """Collects the frames of one episode, then writes them as an animated GIF or a PNG.

    Memory and GIF size stay bounded whatever the episode's length: once ``max_frames`` frames
    are held, every other one is dropped and from then on only every second capture is kept
    (and so on), so an 800-step episode ends with at most ``max_frames`` evenly spaced frames.
    The latest capture is always kept, so the last frame is the episode's end.
    """

    def __init__(self, *, scale: float = 1.0, max_frames: int = 300):
        if max_frames < 2:
            raise ValueError(f"max_frames must be at least 2, got {max_frames}")
        self.scale = scale
        self.max_frames = max_frames
        self.stride = 1  # keep every stride-th capture
        self.captures = 0
        self._kept: list[Image.Image] = []
        self._latest: Image.Image | None = None
        self._latest_kept = False

    def capture(self, combat: Combat, index: int = 0, aims: np.ndarray | None = None,
                step: int | None = None) -> None:
        """Render combat slot ``index`` now (call it after each env step; ``step``: which one)."""
        frame = to_palette(render_frame(combat, index, scale=self.scale, aims=aims, step=step))
        keep = self.captures % self.stride == 0
        self.captures += 1
        self._latest, self._latest_kept = frame, keep
        if not keep:
            return
        self._kept.append(frame)
        if len(self._kept) >= self.max_frames:
            self._kept = self._kept[::2]
            self.stride *= 2
            self._latest_kept = self._kept[-1] is frame

    @property
    def frames(self) -> list[Image.Image]:
        """The frames a GIF would show, in order: the kept ones, then the latest capture."""
        if self._latest is None:
            return []
        return self._kept if self._latest_kept else [*self._kept, self._latest]

    def save_gif(self, path: str | Path, fps: float = 20.0) -> Path:
        """Write the frames as a GIF that loops forever, ``fps`` frames per second."""
        frames = self._need_frames()
        path = Path(path)
        duration = max(20, round(1000 / fps))  # ms; most viewers slow down anything faster than 20 ms
        durations = [duration] * len(frames)
        durations[-1] = max(duration, 1500)  # hold the end so the outcome can be seen before the loop
        frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                       duration=durations, optimize=False, disposal=1)
        return path

    def save_png(self, path: str | Path, frame: int = -1) -> Path:
        """Write one frame (the last by default) as a PNG."""
        path = Path(path)
        self._need_frames()[frame].convert("RGB").save(path, format="PNG")
        return path

    def _need_frames(self) -> list[Image.Image]:
        frames = self.frames
        if not frames:
            raise ValueError("the recorder has no frames: call capture() first")
        return frames
