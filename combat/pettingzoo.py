"""``CombatParallelEnv``: one combat as a PettingZoo ``ParallelEnv``, for tools that speak that API.

Each of our units is an agent named by its type and its index among the units of that type
(``marine_0``, ``dropship_1``, ``siege_tank_0``). Its observation is its row of the
``CombatEnv`` observation, and its action the paper's continuous vector: three entries
(``act``, ``angle``, ``distance``), four for the types with a mode (Dropships, Siege Tanks; see
``combat.actions``).

PettingZoo conventions: an agent that dies is reported ``terminated`` in that step and leaves
``agents``; when one side is eliminated every remaining agent terminates, and at the step limit
every remaining agent truncates, so ``agents`` is empty and the next call must be ``reset``.
Actions of agents that are missing from the dict get a harmless default (move to where it
stands, keep its mode); actions for agents that are already dead are ignored.

The underlying ``CombatEnv`` runs with ``auto_reset=False``: a finished combat stays as it ended
until ``reset``, so the final observation, ``render()`` and ``combat`` all show the end of the
episode.
Episode ``k`` after ``reset(seed=s)`` is episode ``k`` of a ``CombatEnv`` seeded ``s``.
"""

from __future__ import annotations

import importlib

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from combat import actions as act
from combat import scenarios as sc
from combat.env import CombatEnv, StepResult


def agent_names(unit_names: tuple[str, ...]) -> list[str]:
    """``type_k`` for the k-th unit of each type, in the order of the units."""
    seen: dict[str, int] = {}
    names = []
    for unit in unit_names:
        names.append(f"{unit}_{seen.get(unit, 0)}")
        seen[unit] = seen.get(unit, 0) + 1
    return names


class CombatParallelEnv(ParallelEnv):
    """One combat of ``scenario`` with each of our units as a PettingZoo agent."""

    metadata = {"name": "bicnet_combat_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, scenario: str | sc.Scenario = "3m_vs_1sz", seed: int | None = None,
                 render_mode: str | None = None, **env_kwargs):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; known: {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self._seed = _fresh_seed() if seed is None else int(seed)
        self._episodes = 0
        self.env = CombatEnv(scenario, 1, seed=self._seed, **env_kwargs, auto_reset=False)
        self.possible_agents = agent_names(self.env.scenario.ours.unit_names)
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._dims = dict(zip(self.possible_agents, self.env.action_space.dims, strict=True))
        self._obs = np.zeros((self.env.n_agents, self.env.obs_dim), np.float32)
        self._make_spaces()

    @property
    def combat(self):
        """The engine state of the one combat (batch slot 0)."""
        return self.env.combat

    # ------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self.action_spaces[agent]

    def _make_spaces(self) -> None:
        """One space object per agent, built once: PettingZoo wants the same object on every call."""
        low, high = self.env.action_space.low, self.env.action_space.high
        self.observation_spaces = {a: spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(low[: self._dims[a]], high[: self._dims[a]], dtype=np.float32)
                              for a in self.possible_agents}

    def _check_agent(self, agent: str) -> None:
        if agent not in self._index:
            raise KeyError(f"unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}")

    # ------------------------------------------------------------ reset / step
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start the next episode (episode 0 of ``seed`` when one is given)."""
        if seed is not None:
            self._seed, self._episodes = int(seed), 0
        obs = self.env.reset(seed=self._seed + self._episodes)[0]
        self._episodes += 1
        alive = self.env.alive[0]
        self.agents = [a for a in self.possible_agents if alive[self._index[a]]]
        self._obs = obs
        return {a: obs[self._index[a]] for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict):
        """Step every living agent at once; returns (obs, rewards, terminations, truncations, infos)."""
        if not self.agents:
            raise RuntimeError("the episode is over (no agents left): call reset() first")
        result = self.env.step(self._action_array(actions))
        live, self._obs = self.agents, result.next_obs[0]
        done, truncated = bool(result.done[0]), bool(result.truncated[0])
        alive = result.next_alive[0]
        obs = {a: self._obs[self._index[a]] for a in live}
        rewards = {a: float(result.reward[0, self._index[a]]) for a in live}
        died = {a: not alive[self._index[a]] for a in live}
        terminations = {a: died[a] or (done and not truncated) for a in live}
        truncations = {a: truncated and not died[a] for a in live}
        infos = {a: self._info(result, done) for a in live}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    @staticmethod
    def _info(result: StepResult, done: bool) -> dict:
        if not done:
            return {}
        return {"won": bool(result.won[0]), "length": int(result.length[0]),
                "episode_return": float(result.episode_return[0])}

    def _action_array(self, actions: dict) -> np.ndarray:
        """The (1, N, A) array for ``CombatEnv``: given actions checked, the rest defaulted."""
        arr = self._default_actions()
        alive = set(self.agents)
        for agent, action in actions.items():
            self._check_agent(agent)
            if agent in alive:
                arr[0, self._index[agent], : self._dims[agent]] = self._checked(agent, action)
        return arr

    def _default_actions(self) -> np.ndarray:
        """Move to where the unit stands (act 0, distance 0), and keep a sieged tank sieged.

        Entries a type does not use are set to the low bound, which is always valid.
        """
        space = self.env.action_space
        arr = np.broadcast_to(space.low, (1, self.env.n_agents, space.size)).copy()
        arr[0, :, :3] = 0.0
        if space.size > 3:
            arr[0, :, 3] = self.combat.sieged[0, : self.env.n_agents]
        return arr

    def _checked(self, agent: str, action) -> np.ndarray:
        """One agent's action as float32 of its own size, or an ActionError naming the agent."""
        dim = self._dims[agent]
        try:
            vec = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as err:
            raise act.ActionError(f"action of {agent!r} must be numeric: {err}") from None
        if vec.shape != (dim,):
            raise act.ActionError(f"action of {agent!r} must have shape ({dim},), got {vec.shape}")
        try:
            return act.validate(vec[None, None], 1, act.ActionSpace((dim,)))[0, 0]
        except act.ActionError as err:
            raise act.ActionError(f"action of {agent!r}: {err}") from None

    # ------------------------------------------------------------ views
    def render(self):
        """An RGB array (H, W, 3) of the combat in ``rgb_array`` mode (needs ``combat.render``)."""
        if self.render_mode != "rgb_array":
            return None
        try:
            render = importlib.import_module("combat.render")
        except ModuleNotFoundError as err:
            if err.name != "combat.render":
                raise  # render.py exists but needs something missing: say so
            return None
        frame = getattr(render, "render_frame", None)
        return None if frame is None else np.asarray(frame(self.combat, 0))

    def state(self) -> np.ndarray:
        """All our agents' observations, concatenated (dead agents observe zeros)."""
        return self._obs.reshape(-1).copy()

    def close(self) -> None:
        pass


def _fresh_seed() -> int:
    """A seed from the operating system's entropy, for ``seed=None`` as in Gymnasium."""
    return int(np.random.SeedSequence().entropy % (2**31))
