"""One typed training configuration, from defaults, a TOML file and command-line flags.

``TrainConfig`` is a flat dataclass; every field carries a one-line docstring right below it
(CleanRL style), which is also the help text of its command-line flag. Defaults follow the paper
(Peng et al. 2017, "Parameter Tuning") where it gives a value: Adam with learning rate 0.002,
batch size 32, at most 800 steps per episode, frame skip 2.

Precedence, lowest first: the dataclass defaults (or a ``base`` config), a TOML file
(``--config path``), then explicit flags. Every source is checked the same way: an unknown key or
a value of the wrong type is rejected with an error that names the key and the reason, and the
merged result goes through ``validate``.

    parser = argparse.ArgumentParser()
    add_cli_flags(parser)
    cfg = from_args(parser.parse_args())
    save(cfg, Path(cfg.run_dir) / "config.toml")
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import inspect
import json
import math
import os
import re
import tempfile
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

MODELS = ("bicnet", "commnet", "ind", "fc", "gmezo")
RNNS = ("gru", "lstm")
REWARDS = ("global", "local")


class ConfigError(ValueError):
    """A configuration source holds an unknown key, a value of the wrong type, or an invalid value."""


@dataclass
class TrainConfig:
    # --- task ---
    scenario: str = "5m_vs_5m"
    """combat scenario: a built-in scenario name or the path of a scenario .toml file"""
    max_steps: int = 800
    """maximum env steps per episode before truncation (paper: 800)"""
    frame_skip: int = 2
    """engine frames per env step (paper: skip frame 2)"""
    reward: Literal["global", "local"] = "global"
    """reward: 'global' (one team reward) or 'local' (eq. 4: per agent, over its reward_k nearest allies and enemies)"""
    reward_k: int = 3
    """K, the nearest allies and enemies each agent's 'local' reward counts"""
    stochastic_attack: bool = False
    """training actions attack with probability action[0] (else when action[0] > 0.5, like the greedy policy)"""
    executed_decisions: bool = False
    """explore and store the attack and mode entries as the 0 or 1 the engine executes (the critic learns both)"""
    decision_flip: float = 0.0
    """with executed_decisions: share of agent-steps in which exploration takes the other decision, in stretches"""
    param_noise: float = 0.0
    """parameter-space exploration: the perturbed actor played is this far (RMS, share of range) from it; 0: off"""
    param_noise_every: int = 50
    """with param_noise: env steps (of each combat) between two draws of the actor's weight noise"""
    decision_noise: float = 0.0
    """state-dependent exploration of the yes/no decisions: the share of them it changes; 0: off"""
    decision_noise_every: int = 50
    """with decision_noise: env steps between two draws (and at each episode's start)"""

    # --- model ---
    model: Literal["bicnet", "commnet", "ind", "fc", "gmezo"] = "bicnet"
    """agent architecture: bicnet, commnet, ind (independent), fc (fully connected) or gmezo"""
    rnn: Literal["gru", "lstm"] = "gru"
    """recurrent cell of the bidirectional communication layer"""
    hidden: int = 32
    """hidden units per layer (and per RNN direction)"""
    circular_angle: bool = False
    """the actor's angle wraps around (no saturated end at west) and critics see it as (cos, sin)"""

    # --- optimisation (Algorithm 1) ---
    batch_size: int = 32
    """transitions per gradient update (paper: 32)"""
    actor_lr: float = 0.002
    """Adam learning rate of the actor (paper: 0.002)"""
    critic_lr: float = 0.002
    """Adam learning rate of the critic (paper: 0.002)"""
    lr_final: float = 1.0
    """both learning rates decay linearly to this fraction of their start over total_steps (1: constant)"""
    gamma: float = 0.99
    """discount factor (the paper's lambda), in (0, 1)"""
    tau: float = 0.01
    """soft target-network update rate, in (0, 1]"""
    n_step: int = 3
    """steps of reward per replay entry: n-step returns, bootstrapped with gamma^n (1: the paper)"""
    updates_per_step: int = 4
    """gradient updates per batched env step once learning has started"""
    reward_scale: float = 10.0
    """factor on every reward before the critic's regression (Eq. 1 rewards are hundredths per step)"""
    grad_clip: float = 0.0
    """cap on each network's gradient norm per update (0: no clipping)"""
    action_reg: float = 0.003
    """weight of the penalty on the actor's squared pre-sigmoid outputs (keeps actions off their bounds)"""
    critic_norm: bool = False
    """a LayerNorm before each hidden ReLU of the critic, bounding how far Q extrapolates (off: the paper)"""
    twin_critic: bool = False
    """TD3: a second critic; the critics' target is the smaller of the two target Q values (off: the paper)"""
    target_noise: float = 0.0
    """TD3: std of the clipped Gaussian noise on the target policy's actions, a fraction of each range (0: none)"""
    target_noise_clip: float = 0.25
    """TD3: the target policy's noise is clipped to +- this fraction of each action entry's range"""
    policy_delay: int = 1
    """TD3: critic updates per actor update and per soft update of the targets (1: the paper)"""
    policy_average: float = 0.000125
    """rate of the moving average of the actor's weights that is evaluated and delivered (0: the actor itself)"""
    average_anchor: float = 0.0
    """weight of a pull of the actor's actions toward its policy average's, in units of the batch's mean
    |sum_i Q_i| (0: none)"""
    average_restart: float = 0.0
    """the average restarts from the actor when the actor's greedy evaluation wins by at least this (0: never)"""
    actor_rollback: float = 0.2
    """the actor restarts (from rollback_to) when that policy's greedy evaluation wins by at least this (0: never)"""
    rollback_to: Literal["average", "best"] = "average"
    """what actor_rollback restarts the actor from: its policy average, or the better of the average and the best
    evaluated policy kept so far (keep_best)"""
    policy_choice: Literal["average", "better"] = "better"
    """with a policy average, what is delivered: the average, or whichever of it and the actor won more of each
    evaluation's games"""
    compile: bool = False
    """the learner's update runs its networks through torch.compile: BiCNet's 1.3x faster on CPU, after a
    first compile of 1-2 min per architecture (cached on disk)"""
    zo_scale: float = 0.1
    """GMEZO: norm of the episodic noise on its critic's last layer (serial trainer; no OU noise then)"""
    zo_lr: float = 0.01
    """GMEZO: zero-order step size on its critic's last layer, per round of num_envs episodes"""
    replay_size: int = 100_000
    """replay capacity in transitions (oldest evicted first)"""

    # --- data collection ---
    num_envs: int = 8
    """combats stepped together by the serial trainer"""
    total_steps: int = 100_000
    """total env steps to train for (summed over the num_envs combats)"""
    learning_starts: int = 1000
    """env steps collected before the first gradient update"""

    # --- exploration (Ornstein-Uhlenbeck noise) ---
    noise_free_envs: int = 0
    """of each num_envs combats, how many play the greedy policy without OU noise (the replay then shows it)"""
    ou_theta: float = 0.15
    """OU mean-reversion rate theta"""
    ou_sigma: float = 0.05
    """OU noise scale sigma at the start of training, a fraction of each action entry's range"""
    ou_sigma_final: float = 0.025
    """OU noise scale sigma after ou_decay_steps (linear decay)"""
    ou_decay_steps: int = 50_000
    """env steps over which sigma decays linearly from ou_sigma to ou_sigma_final"""

    # --- evaluation, checkpoints, bookkeeping ---
    eval_every: int = 10_000
    """env steps between evaluations against the built-in AI"""
    eval_episodes: int = 100
    """episodes per evaluation (paper: 100 independent games)"""
    keep_best: bool = True
    """keep the delivered policy of the best evaluation so far (best_policy.pt); at the end, test it and
    the final one on test_episodes held-out games (test.json)"""
    test_episodes: int = 500
    """held-out games of that final test (500: a 95 % interval of about +-0.035 at a win rate of 0.8)"""
    checkpoint_every: int = 10_000
    """env steps between checkpoints"""
    seed: int = 0
    """random seed (envs, networks, noise, replay sampling)"""
    device: str = "cpu"
    """torch device: 'cpu', 'cuda', 'cuda:N', 'mps' or 'auto' (cuda when available, else cpu)"""
    run_dir: str = "runs/default"
    """directory for this run's config, checkpoints and logs"""


def _field_docs() -> dict[str, str]:
    """The docstring below each field of ``TrainConfig``, read from this module's source."""
    try:
        tree = ast.parse(inspect.getsource(TrainConfig))
    except (OSError, TypeError):  # no source available (e.g. frozen); flags just lose their help
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for stmt, nxt in zip(body, body[1:], strict=False):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


# How a run is computed, not what it learns (but for float rounding): a run may go on with other values
# of these, and two runs that differ only in them are runs of the same experiment.
EXECUTION_FIELDS = ("run_dir", "device", "compile")

FIELD_DOCS: dict[str, str] = _field_docs()
FIELD_TYPES: dict[str, Any] = typing.get_type_hints(TrainConfig)
FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(TrainConfig))
DEFAULTS = TrainConfig()
# What a saved config (a run's config.toml, a grid's result) that lacks a field ran with, where that is not
# today's default: the field's value before it existed (runs saved before session 19 delivered the average alone,
# runs saved before session 24 never rolled the actor back, runs saved before session 6 had one-step returns)
ABSENT_MEANS: dict[str, Any] = {"average_restart": 0.0, "policy_choice": "average", "actor_rollback": 0.0, "n_step": 1}


# ----------------------------------------------------------------------------- type checking

def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[hint]


def _check_value(key: str, value: Any, source: str) -> Any:
    """``value`` converted to the type of field ``key``; ConfigError naming the key if it does not fit."""
    if key not in FIELD_TYPES:
        close = difflib.get_close_matches(key, FIELD_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"{source}: unknown key {key!r}{hint}")
    hint = FIELD_TYPES[key]
    ok = False
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            value = float(value)
    elif hint is str:
        ok = isinstance(value, str)
    elif typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if isinstance(value, str) and value not in choices:
            raise ConfigError(f"{source}: key {key!r} must be {_type_name(hint)}, got {value!r}")
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(
            f"{source}: key {key!r} must be {_type_name(hint)}, got {type(value).__name__} {value!r}"
        )
    return value


def _normalise_key(key: Any) -> Any:
    return key.replace("-", "_") if isinstance(key, str) else key


# ----------------------------------------------------------------------------- validation

_DEVICE_RE = re.compile(r"^(cpu|auto|mps|cuda(:\d+)?)$")


def _is_scenario_file(name: str) -> bool:
    """A path rather than a built-in name (the rule of ``combat.scenarios.load``)."""
    return name.endswith(".toml") or "/" in name or bool(Path(name).suffix)


def _check_scenario(name: str) -> str | None:
    """None if ``name`` is a known scenario or a scenario file that loads (parsed and checked now,
    so that a typo in a file stops a run before anything starts), else the reason."""
    from combat import scenarios  # lazy: the config module stays importable without the simulator loaded

    if _is_scenario_file(name):
        try:
            scenarios.load(name)
        except scenarios.ScenarioError as err:
            return str(err)
        return None
    known = scenarios.builtin_names()
    if name in known:
        return None
    return f"unknown scenario {name!r}; known scenarios: {', '.join(known)} (or give the path of a .toml file)"


def validate(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` itself if every field has the right type and a sensible value; ConfigError otherwise."""
    for name in FIELD_NAMES:  # also catches TrainConfig(...) built by hand with wrong types
        setattr(cfg, name, _check_value(name, getattr(cfg, name), "config"))
    errors: list[str] = []

    def need(cond: bool, message: str) -> None:
        if not cond:
            errors.append(message)

    for name in ("max_steps", "frame_skip", "reward_k", "hidden", "batch_size", "updates_per_step", "policy_delay",
                 "replay_size", "n_step", "num_envs", "total_steps", "ou_decay_steps", "eval_every",
                 "param_noise_every", "decision_noise_every", "eval_episodes", "test_episodes", "checkpoint_every"):
        need(getattr(cfg, name) >= 1, f"{name} must be a positive integer, got {getattr(cfg, name)}")
    need(cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}")
    need(cfg.seed >= 0, f"seed must be >= 0, got {cfg.seed}")
    for name in ("actor_lr", "critic_lr"):
        value = getattr(cfg, name)
        need(math.isfinite(value) and value > 0, f"{name} must be a positive number, got {value}")
    need(0 < cfg.lr_final <= 1, f"lr_final must be in (0, 1], got {cfg.lr_final}")
    need(0 < cfg.gamma < 1, f"gamma must be in (0, 1), got {cfg.gamma}")
    need(0 < cfg.tau <= 1, f"tau must be in (0, 1], got {cfg.tau}")
    need(0 <= cfg.policy_average < 1, f"policy_average must be in [0, 1), got {cfg.policy_average}")
    need(0 <= cfg.average_restart <= 1, f"average_restart must be in [0, 1], got {cfg.average_restart}")
    need(not cfg.average_restart or cfg.policy_average,
         f"average_restart {cfg.average_restart} needs a policy average (policy_average > 0)")
    need(math.isfinite(cfg.average_anchor) and cfg.average_anchor >= 0,
         f"average_anchor must be a number >= 0, got {cfg.average_anchor}")
    need(not cfg.average_anchor or cfg.policy_average,
         f"average_anchor {cfg.average_anchor} needs a policy average (policy_average > 0)")
    need(0 <= cfg.actor_rollback <= 1, f"actor_rollback must be in [0, 1], got {cfg.actor_rollback}")
    need(not cfg.actor_rollback or cfg.policy_average,
         f"actor_rollback {cfg.actor_rollback} needs a policy average (policy_average > 0)")
    need(cfg.rollback_to != "best" or cfg.keep_best, "rollback_to 'best' needs the best policy kept (keep_best)")
    need(0 <= cfg.noise_free_envs < cfg.num_envs,
         f"noise_free_envs must be in [0, num_envs) = [0, {cfg.num_envs}), got {cfg.noise_free_envs}")
    need(0 <= cfg.decision_flip < 0.5, f"decision_flip must be in [0, 0.5), got {cfg.decision_flip}")
    need(0 <= cfg.param_noise < 1, f"param_noise must be in [0, 1), got {cfg.param_noise}")
    need(0 <= cfg.decision_noise < 0.5, f"decision_noise must be in [0, 0.5), got {cfg.decision_noise}")
    for name in ("reward_scale", "grad_clip", "action_reg", "zo_scale", "zo_lr", "target_noise", "target_noise_clip"):
        value = getattr(cfg, name)
        need(math.isfinite(value) and value >= 0, f"{name} must be a number >= 0, got {value}")
    need(cfg.reward_scale > 0, f"reward_scale must be > 0, got {cfg.reward_scale}")
    need(math.isfinite(cfg.ou_theta) and cfg.ou_theta >= 0, f"ou_theta must be >= 0, got {cfg.ou_theta}")
    for name in ("ou_sigma", "ou_sigma_final"):
        value = getattr(cfg, name)
        need(math.isfinite(value) and value >= 0, f"{name} must be >= 0, got {value}")
    need(bool(_DEVICE_RE.match(cfg.device)),
         f"device must be 'cpu', 'cuda', 'cuda:N', 'mps' or 'auto', got {cfg.device!r}")
    need(cfg.run_dir.strip() != "", "run_dir must not be empty")
    scenario_problem = _check_scenario(cfg.scenario)
    if scenario_problem:
        errors.append(scenario_problem)
    elif _is_scenario_file(cfg.scenario):  # absolute: a run resumed from another directory still finds it
        cfg.scenario = str(Path(cfg.scenario).resolve())
    if errors:
        raise ConfigError("invalid config: " + "; ".join(errors))
    return cfg


# ----------------------------------------------------------------------------- sources

def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as a flat ``{field: value}`` dict of plain Python scalars."""
    return dataclasses.asdict(cfg)


def apply_overrides(cfg: TrainConfig, overrides: Mapping[str, Any], *, source: str = "overrides") -> TrainConfig:
    """A new, validated config: ``cfg`` with ``overrides`` applied (keys may use '-' or '_').

    ``cfg`` is not modified. Unknown keys and values of the wrong type raise ConfigError naming the
    key; ``source`` (a file name, "flags", ...) prefixes the message.
    """
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{source}: expected a mapping of keys to values, got {type(overrides).__name__}")
    changes = {}
    for key, value in overrides.items():
        name = _normalise_key(key)
        if not isinstance(name, str):
            raise ConfigError(f"{source}: keys must be strings, got {key!r}")
        changes[name] = _check_value(name, value, source)
    return validate(dataclasses.replace(cfg, **changes))


def from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """A validated config from a (possibly partial) dict, the rest from the defaults."""
    return apply_overrides(TrainConfig(), data, source="dict")


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """The raw key/value table of a TOML file; ConfigError naming the file if unreadable or malformed."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {err}") from None
    except OSError as err:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {err}") from None


def load_toml(path: str | os.PathLike, base: TrainConfig | None = None) -> TrainConfig:
    """A validated config from a flat TOML file over ``base`` (default: the dataclass defaults)."""
    data = read_toml(path)
    cfg = base if base is not None else TrainConfig()
    try:
        return apply_overrides(cfg, data, source=str(path))
    except ConfigError as err:
        message = str(err)
        if not message.startswith(str(path)):
            message = f"{path}: {message}"
        raise ConfigError(message) from None


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # shortest round-tripping form; always has '.', 'e' or is inf/nan
    if isinstance(value, str):
        return json.dumps(value)  # JSON string escapes are a subset of TOML basic-string escapes
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as a TOML scalar")


def dumps(cfg: TrainConfig) -> str:
    """The config as TOML text: one ``key = value`` line per field, each under its doc as a comment."""
    lines = ["# bicnet training config (bicnet.config.TrainConfig)", ""]
    for name, value in to_dict(cfg).items():
        doc = FIELD_DOCS.get(name)
        if doc:
            lines.append(f"# {doc}")
        lines.append(f"{name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def save(cfg: TrainConfig, path: str | os.PathLike) -> Path:
    """Write ``cfg`` as a TOML file that ``load_toml`` reads back equal (atomically; parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = dumps(cfg)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# ----------------------------------------------------------------------------- command line

def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resolve_device(name: str) -> str:
    """The torch device a run uses for the config's ``device``: ``auto`` becomes cuda when this torch
    sees a GPU, else cpu; a named device this machine lacks is a ``ConfigError``, so a run stops
    with a clear message before it starts. (``validate`` checks only the spelling: a config
    written here may be meant for a GPU machine elsewhere.)"""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r}: this torch ({torch.__version__}) sees no CUDA GPU; "
                              "use --device cpu, or auto to take a GPU when there is one")
        index = int(name.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s), "
                              f"numbered from 0")
    if name == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("device 'mps': this torch or machine has no Apple MPS device; use --device cpu")
    return name


def add_cli_flags(parser: argparse.ArgumentParser, *, config_flag: bool = True,
                  shown_defaults: Mapping[str, str] | None = None) -> argparse.ArgumentParser:
    """Add one ``--kebab-case`` flag per field (default None, so unset flags do not override) and ``--config``.

    The flag's type comes from the field's annotation (a Literal gives ``choices``), booleans become
    ``--flag/--no-flag``, and the help is the field's doc plus its default (or, for a command that
    chooses its own, the text ``shown_defaults`` gives for that field).
    """
    shown_defaults = shown_defaults or {}
    if config_flag:
        parser.add_argument("--config", default=None, metavar="PATH",
                            help="TOML file of config values (overridden by explicit flags)")
    for f in dataclasses.fields(TrainConfig):
        hint = FIELD_TYPES[f.name]
        doc = FIELD_DOCS.get(f.name, "")
        default = shown_defaults.get(f.name, repr(f.default))
        help_text = f"{doc} (default: {default})".strip().replace("%", "%%")
        kwargs: dict[str, Any] = {"default": None, "dest": f.name, "help": help_text}
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is Literal:
            kwargs["type"] = str
            kwargs["choices"] = typing.get_args(hint)
        else:
            kwargs["type"] = hint
            kwargs["metavar"] = {int: "INT", float: "FLOAT", str: "STR"}[hint]
        parser.add_argument(_flag(f.name), **kwargs)
    return parser


def from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The validated config of parsed flags: ``base`` (or defaults) < ``--config`` file < explicit flags."""
    cfg = base if base is not None else TrainConfig()
    config_path = getattr(args, "config", None)
    if config_path:
        cfg = load_toml(config_path, base=cfg)
    flags = {name: getattr(args, name) for name in FIELD_NAMES if getattr(args, name, None) is not None}
    return apply_overrides(cfg, flags, source="command line") if flags else validate(dataclasses.replace(cfg))
