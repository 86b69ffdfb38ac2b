"""Playing one episode and recording it as a GIF: ``play_and_record`` is the one function that does it
(``bicnet record``, and the evaluator's GIF of every evaluated weights version).

The last frame of the GIF is the combat's terminal state (the frame the last side fell, or the
step limit): the env runs with ``auto_reset=False``, so after the step that ends the episode the
combat stays as it ended and is captured and counted directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from bicnet.outputs import output_file
from combat import policies
from combat.engine import Combat
from combat.env import CombatEnv
from combat.render import Recorder


@dataclass(frozen=True)
class RecordedEpisode:
    """How a recorded episode ended, counted on its terminal state."""

    scenario: str
    policy: str
    seed: int
    steps: int
    won: bool
    truncated: bool
    ours_alive: int
    ours_total: int
    enemies_alive: int
    enemies_total: int
    gif: Path
    png: Path | None = None

    @property
    def outcome(self) -> str:
        return "won" if self.won else "ran out of steps" if self.truncated else "lost"

    def summary(self) -> str:
        """One line, e.g. ``5m_vs_5m, policy builtin, seed 0: won in 87 steps (...) -> replay.gif``."""
        return (f"{self.scenario}, policy {self.policy}, seed {self.seed}: {self.outcome} in {self.steps} "
                f"steps ({self.ours_alive} of {self.ours_total} ours alive, {self.enemies_alive} of "
                f"{self.enemies_total} enemies) -> {self.gif}")


def _alive_counts(combat: Combat, index: int = 0) -> tuple[int, int, int, int]:
    """(ours alive, ours, enemies alive, enemies) in combat slot ``index``."""
    team, alive = combat.table.team, combat.alive[index]
    return (int(alive[team == 0].sum()), int((team == 0).sum()),
            int(alive[team == 1].sum()), int((team == 1).sum()))


def play_and_record(scenario: str, policy: str, seed: int, out: str | Path, *, max_steps: int | None = None,
                    png: bool = False, fps: float = 20.0, scale: float = 1.0, progress: bool = True,
                    act: Callable | None = None, frame_skip: int | None = None,
                    max_frames: int = 300) -> RecordedEpisode:
    """Play one episode with our side on scripted ``policy`` against the scenario's enemy; write the GIF.

    ``act``: a learned policy's ``act(obs, alive)`` (greedy) plays instead, and ``policy`` only
    names it. The GIF's first frame is the start, its last the terminal state; with ``png`` the
    last frame is also written beside the GIF (same name, ``.png``). ``out`` is checked before the
    episode is played (``outputs.output_file``): its folder must exist.
    """
    if act is None:
        policies.get(policy)  # an unknown name fails here, before any work, with the known names
    out = output_file(out, "--out", ".gif")
    env = CombatEnv(scenario, 1, seed=seed, frame_skip=frame_skip, max_steps=max_steps, auto_reset=False)
    recorder = Recorder(scale=scale, max_frames=max_frames)
    recorder.capture(env.combat, 0, step=0)
    obs, alive = env.observe(), env.alive
    with _progress(progress) as bar:
        task = bar.add_task(env.scenario.name, total=env.max_steps)
        step = 0
        while True:
            result = env.step_policy(policy) if act is None else env.step(act(obs, alive))
            step += 1
            bar.advance(task)
            recorder.capture(env.combat, 0, step=step)  # after the last step: the terminal state
            if result.done[0]:
                break
            obs, alive = result.obs, result.alive
    recorder.save_gif(out, fps=fps)
    png_path = recorder.save_png(out.with_suffix(".png")) if png else None
    return RecordedEpisode(env.scenario.name, policy, seed, int(result.length[0]), bool(result.won[0]),
                         bool(result.truncated[0]), *_alive_counts(env.combat), gif=out, png=png_path)


def _progress(enabled: bool) -> Progress:
    """A progress bar on stderr, shown only on a terminal and erased when the episode ends."""
    console = Console(stderr=True)
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=console, transient=True, disable=not (enabled and console.is_terminal))

