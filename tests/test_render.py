"""Pictures of combats (combat.render) and the commands that record them (bicnet record)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from bicnet import cli
from bicnet.recording import play_and_record
from combat import render
from combat import scenarios as sc
from combat.engine import Combat
from combat.env import CombatEnv

RESULT_LINE = re.compile(r"^(\w+), policy (\w+), seed (\d+): (won|lost|ran out of steps) in (\d+) steps "
                         r"\((\d+) of (\d+) ours alive, (\d+) of (\d+) enemies\) -> (.+\.gif)$", re.M)


def fresh(name: str = "5m_vs_5m", seed: int = 0) -> Combat:
    combat = Combat(sc.load(name), 1)
    combat.reset(np.array([0]), np.array([seed]))
    return combat


def pixel(image: Image.Image, point, scale: float) -> tuple[int, int, int]:
    return image.getpixel((int(point[0] * scale), int(point[1] * scale)))


def body_point(combat: Combat, u: int) -> np.ndarray:
    """A point inside unit ``u``'s box, off its centre (where its letter is) and below its bars."""
    return combat.pos[0, u] + combat.table.half[u] * np.array([-0.6, 0.6])


def spread_out(combat: Combat) -> None:
    """Units far apart on a row, so no body, bar or letter covers another's."""
    combat.pos[0] = np.stack([np.linspace(60, 580, combat.n_units), np.full(combat.n_units, 300.0)], -1)


# ------------------------------------------------------------------------------------------ frames
@pytest.mark.parametrize("scale", [1.0, 1.5, 0.5])
def test_frame_is_the_map_size_times_scale(scale):
    image = render.render_frame(fresh(), scale=scale)
    assert image.mode == "RGB"
    assert image.size == (round(640 * scale), round(480 * scale))


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_each_unit_is_drawn_in_its_team_colour_where_it_stands(scale):
    combat = fresh()
    spread_out(combat)
    image = render.render_frame(combat, scale=scale)
    for u in range(combat.n_units):
        team = combat.table.team[u]
        assert pixel(image, body_point(combat, u), scale) == render.TEAM_FILL[team], f"unit {u}"
    assert pixel(image, (330, 420), scale) in (render.BACKGROUND, render.GRID)  # empty ground


def test_dead_units_and_riders_have_no_body():
    combat = fresh("2ds_2t_vs_1u")
    spread_out(combat)
    combat.carrier[0, 2] = 0  # the first Siege Tank rides in the first Dropship
    combat.alive[0, 4] = False  # the Ultralisk is dead
    combat.hp[0, 4] = 0
    image = render.render_frame(combat, legend=False)  # the legend's swatches hold every team colour
    assert pixel(image, body_point(combat, 2), 1) in (render.BACKGROUND, render.GRID)
    assert pixel(image, body_point(combat, 4), 1) != render.TEAM_FILL[1]
    assert render.DEAD[1] in {c for _, c in image.getcolors(1 << 16)}  # its X is there
    assert render.TEAM_FILL[1] not in {c for _, c in image.getcolors(1 << 16)}


def test_air_units_and_sieged_tanks_are_drawn_differently_from_ground_units():
    combat = fresh("2ds_2t_vs_1u")
    spread_out(combat)
    combat.sieged[0, 3] = True
    image = render.render_frame(combat)
    assert pixel(image, body_point(combat, 0), 1) != render.TEAM_FILL[0]  # dropship: outlined ellipse
    assert pixel(image, combat.pos[0, 0] + (0, 10), 1) == render.AIR_FILL[0]
    assert pixel(image, body_point(combat, 2), 1) == render.TEAM_FILL[0]  # tank: a full box
    assert pixel(image, body_point(combat, 3), 1) in (render.BACKGROUND, render.GRID)  # sieged: a diamond


def test_shots_and_aims_are_drawn():
    combat = fresh()
    spread_out(combat)
    combat.step_shots[0, 0] = 9  # unit 0 shot the last enemy during the step
    aims = np.full((5, 2), np.nan, np.float32)
    aims[1] = (200, 100)
    image = render.render_frame(combat, aims=aims)
    middle = (combat.pos[0, 0] + combat.pos[0, 9]) / 2
    assert pixel(image, middle, 1) == render.TEAM_SHOT[0]
    assert pixel(image, (200, 100), 1) == render.AIM
    assert pixel(image, (200, 120), 1) != render.AIM  # a NaN aim draws nothing: only unit 1's cross


def test_health_bars_show_the_fraction_left():
    combat = fresh("3m_vs_1zl")
    spread_out(combat)
    zealot = 3
    combat.hp[0, zealot] = combat.table.hp[zealot] * 0.2
    image = render.render_frame(combat, scale=2)
    colours = {c for _, c in image.getcolors(1 << 16)}
    assert render.SHIELD in colours  # the Zealot has a shield bar; Marines have none
    assert render.HP_COLOURS[-1][1] in colours  # the Zealot's low hit points are red
    assert render.HP_COLOURS[0][1] in colours  # the Marines' full hit points are green


# ------------------------------------------------------------------------------------------ recorder
def test_gif_of_a_short_episode_has_its_frames_and_loops(tmp_path):
    env = CombatEnv("5m_vs_5m", 1, seed=3)
    recorder = render.Recorder()
    recorder.capture(env.combat, 0)
    for _ in range(12):
        env.step_policy("builtin")
        recorder.capture(env.combat, 0)
    gif = recorder.save_gif(tmp_path / "short.gif", fps=10)
    png = recorder.save_png(tmp_path / "last.png")
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size == (640, 480)
        assert im.n_frames == 13
        assert im.info["loop"] == 0
        assert im.info["duration"] == 100
    with Image.open(png) as im:
        assert im.format == "PNG"
        expected = render.to_palette(render.render_frame(env.combat)).convert("RGB")
        assert np.array_equal(np.asarray(im.convert("RGB")), np.asarray(expected))  # the last capture


def test_recorder_thins_long_episodes_and_keeps_the_last_frame():
    env = CombatEnv("5m_vs_5m", 1, seed=0)
    recorder = render.Recorder(max_frames=8)
    for _ in range(40):
        recorder.capture(env.combat, 0)
        env.step_policy("hold")
    recorder.capture(env.combat, 0)
    assert 4 <= len(recorder.frames) <= 9
    assert recorder.stride > 1
    last = render.to_palette(render.render_frame(env.combat))
    assert np.array_equal(np.asarray(recorder.frames[-1]), np.asarray(last))


def test_an_empty_recorder_says_so(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        render.Recorder().save_gif(tmp_path / "x.gif")


# ------------------------------------------------------------------------------------------ commands
def test_replay_writes_the_gif_and_prints_the_result(tmp_path, capsys):
    out = tmp_path / "sub" / "replay.gif"
    out.parent.mkdir()  # the folder must exist (tests/test_bad_paths.py)
    assert cli.main(["record", "--out", str(out), "--png", "--seed", "2"]) == 0
    line = RESULT_LINE.search(capsys.readouterr().out)
    assert line is not None
    scenario, policy, seed, outcome, steps, ours, n_ours, enemies, n_enemies, path = line.groups()
    assert (scenario, policy, seed, path, n_ours, n_enemies) == ("5m_vs_5m", "builtin", "2", str(out), "5", "5")
    assert (outcome == "won") == (int(enemies) == 0 < int(ours))
    with Image.open(out) as im:
        assert im.n_frames == int(steps) + 1  # the start and one frame per step
    assert out.with_suffix(".png").is_file()


def test_the_last_frame_is_the_terminal_state(tmp_path):
    """The recording ends on the combat as the last step left it, its last shots included."""
    result = play_and_record("5m_vs_5m", "weakest", 0, tmp_path / "r.gif", png=True, progress=False)
    plain = CombatEnv("5m_vs_5m", 1, seed=0, auto_reset=False)  # the same episode, unrecorded
    for _ in range(result.steps):
        step = plain.step_policy("weakest")
    assert step.done[0] and int(step.length[0]) == result.steps and bool(step.won[0]) == result.won
    assert int(step.next_alive[0].sum()) == result.ours_alive
    assert plain.finished[0] and (plain.combat.step_shots[0] >= 0).any()  # the killing blow was shot
    expected = render.to_palette(render.render_frame(plain.combat, step=result.steps)).convert("RGB")
    with Image.open(result.png) as im:
        assert np.array_equal(np.asarray(im.convert("RGB")), np.asarray(expected))
    assert (result.ours_alive == 0) != (result.enemies_alive == 0)  # one side was wiped out
    map_only = render.render_frame(plain.combat, legend=False)  # the legend's swatches hold every team colour
    colours = {c for _, c in map_only.getcolors(1 << 16)}
    loser = 1 if result.won else 0
    assert render.TEAM_FILL[loser] not in colours  # no loser left standing, unlike the start
    assert render.TEAM_FILL[1 - loser] in colours


def test_a_frame_has_a_legend_and_a_caption_with_the_env_step():
    """Which colour is whose and what the marks are, along the bottom; the env step in the caption."""
    env = CombatEnv("5m_vs_5m", 1, seed=0)
    for _ in range(3):
        env.step_policy("builtin")
    with_legend, bare = render.render_frame(env.combat, step=3), render.render_frame(env.combat, legend=False)
    bottom = np.asarray(with_legend)[-12:]
    colours = {tuple(int(v) for v in c) for c in bottom.reshape(-1, 3)}
    assert {*render.TEAM_FILL, render.SHIELD, render.HP_COLOURS[0][1]} <= colours
    assert not np.array_equal(np.asarray(bare)[-12:], bottom)
    assert render._caption(env.combat, 0, step=3).startswith("5m_vs_5m   step 3 (frame 6)")


def test_replay_max_steps_ends_the_episode(tmp_path, capsys):
    out = tmp_path / "r.gif"
    assert cli.main(["record", "--policy", "hold", "--max-steps", "5", "--out", str(out)]) == 0
    assert "ran out of steps in 5 steps" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.n_frames == 6


def test_bad_scenario_is_exit_code_2_with_the_known_ones(tmp_path, capsys):
    assert cli.main(["record", "--scenario", "nope", "--out", str(tmp_path / "r.gif")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bicnet record: error: unknown scenario 'nope'")
    assert "known scenarios:" in err and "5m_vs_5m" in err and "2ds_2t_vs_1u" in err
    assert not (tmp_path / "r.gif").exists()


def test_bad_policy_is_exit_code_2_with_the_known_ones(tmp_path, capsys):
    assert cli.main(["record", "--policy", "nope", "--out", str(tmp_path / "r.gif")]) == 2
    err = capsys.readouterr().err
    assert "bicnet record: error: unknown policy 'nope'; known policies: builtin, weakest" in err
