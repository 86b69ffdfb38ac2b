"""TrainConfig: paper defaults, TOML round trip, precedence defaults < file < flags, clear errors."""

from __future__ import annotations

import argparse
import dataclasses
import tomllib

import pytest

from bicnet import config as C
from bicnet.config import ConfigError, TrainConfig


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    C.add_cli_flags(parser)
    return parser.parse_args(argv)


def test_paper_defaults_and_every_field_documented():
    cfg = TrainConfig()
    assert (cfg.actor_lr, cfg.critic_lr, cfg.batch_size, cfg.max_steps, cfg.frame_skip) == (0.002, 0.002, 32, 800, 2)
    assert (cfg.scenario, cfg.model, cfg.rnn, cfg.reward, cfg.device) == ("5m_vs_5m", "bicnet", "gru", "global", "cpu")
    # tuned on 3m_vs_1sz (docs/training.md): the paper gives none of these
    assert cfg.stochastic_attack is False
    tuned = (cfg.reward_scale, cfg.action_reg, cfg.grad_clip, cfg.hidden, cfg.updates_per_step)
    assert tuned == (10.0, 0.003, 0.0, 32, 4)
    C.validate(cfg)
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    for name in names:
        doc = C.FIELD_DOCS.get(name)
        assert doc and "\n" not in doc, f"field {name} has no one-line doc"


def test_toml_round_trip(tmp_path):
    cfg = TrainConfig(scenario="10m_vs_13z", model="commnet", hidden=128, gamma=0.95, tau=1.0,
                      stochastic_attack=False, run_dir='runs/odd "name"\\x', actor_lr=1e-5, device="cuda:1")
    path = C.save(cfg, tmp_path / "sub" / "config.toml")
    text = path.read_text()
    assert "# hidden units per layer" in text  # field docs are written as comments
    assert tomllib.loads(text)["hidden"] == 128
    back = C.load_toml(path)
    assert back == cfg
    assert C.to_dict(back) == C.to_dict(cfg)
    assert not [p for p in path.parent.iterdir() if p.name != "config.toml"]  # no temp file left


def test_defaults_round_trip(tmp_path):
    assert C.load_toml(C.save(TrainConfig(), tmp_path / "c.toml")) == TrainConfig()


def test_precedence_defaults_file_flags(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('hidden = 128\nmodel = "commnet"\nactor_lr = 1\nstochastic_attack = false\n')
    cfg = C.from_args(parse(["--config", str(path), "--hidden", "256", "--critic-lr", "0.01"]))
    assert cfg.hidden == 256  # flag beats file
    assert cfg.model == "commnet"  # file beats default
    assert cfg.actor_lr == 1.0 and isinstance(cfg.actor_lr, float)  # TOML int accepted for a float field
    assert cfg.critic_lr == 0.01  # flag beats default
    assert cfg.stochastic_attack is False
    assert cfg.batch_size == 32  # default
    # bool flags both ways, overriding the file
    assert C.from_args(parse(["--config", str(path), "--stochastic-attack"])).stochastic_attack is True
    assert C.from_args(parse(["--no-stochastic-attack"])).stochastic_attack is False
    # no flags, no file: the defaults, or the base
    assert C.from_args(parse([])) == TrainConfig()
    base = TrainConfig(seed=7, hidden=32)
    cfg = C.from_args(parse(["--config", str(path)]), base=base)
    assert (cfg.seed, cfg.hidden) == (7, 128)
    assert base.hidden == 32  # base untouched


def test_cli_flags_types_and_help():
    parser = argparse.ArgumentParser()
    C.add_cli_flags(parser)
    args = parser.parse_args([])
    for f in dataclasses.fields(TrainConfig):
        assert getattr(args, f.name) is None  # unset flags never override
    args = parser.parse_args(["--total-steps", "5", "--tau", "0.5", "--model", "fc", "--run-dir", "x"])
    assert (args.total_steps, args.tau, args.model, args.run_dir) == (5, 0.5, "fc", "x")
    with pytest.raises(SystemExit):
        parser.parse_args(["--model", "nope"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--hidden", "1.5"])
    help_text = parser.format_help()
    assert "--ou-sigma-final" in help_text and "--no-stochastic-attack" in help_text
    assert "soft target-network update rate" in help_text


def test_unknown_key_is_rejected_with_its_name(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("hiden = 64\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*unknown key 'hiden'.*did you mean 'hidden'"):
        C.load_toml(path)
    path.write_text("[train]\nhidden = 64\n")
    with pytest.raises(ConfigError, match="unknown key 'train'"):
        C.load_toml(path)


@pytest.mark.parametrize(
    "line, pattern",
    [
        ('hidden = "64"', r"key 'hidden' must be an integer, got str"),
        ("hidden = 64.0", r"key 'hidden' must be an integer, got float"),
        ("hidden = true", r"key 'hidden' must be an integer, got bool"),
        ('gamma = "0.9"', r"key 'gamma' must be a number"),
        ("stochastic_attack = 1", r"key 'stochastic_attack' must be a boolean"),
        ('model = "transformer"', r"key 'model' must be one of 'bicnet', 'commnet'"),
        ("scenario = 5", r"key 'scenario' must be a string"),
    ],
)
def test_wrong_type_is_rejected_with_key_and_reason(tmp_path, line, pattern):
    path = tmp_path / "c.toml"
    path.write_text(line + "\n")
    with pytest.raises(ConfigError, match=pattern):
        C.load_toml(path)


def test_bad_toml_and_missing_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("hidden = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        C.load_toml(path)
    with pytest.raises(ConfigError, match="does not exist"):
        C.load_toml(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "overrides, pattern",
    [
        ({"gamma": 1.0}, r"gamma must be in \(0, 1\)"),
        ({"gamma": 0.0}, r"gamma must be in \(0, 1\)"),
        ({"tau": 0.0}, r"tau must be in \(0, 1\]"),
        ({"tau": 1.5}, r"tau must be in \(0, 1\]"),
        ({"batch_size": 0}, "batch_size must be a positive integer"),
        ({"num_envs": -1}, "num_envs must be a positive integer"),
        ({"actor_lr": 0.0}, "actor_lr must be a positive number"),
        ({"learning_starts": -1}, "learning_starts must be >= 0"),
        ({"device": "gpu"}, "device must be"),
        ({"reward_scale": 0.0}, "reward_scale must be > 0"),
        ({"grad_clip": -1.0}, "grad_clip must be a number >= 0"),
        ({"action_reg": float("nan")}, "action_reg must be a number >= 0"),
        ({"policy_average": 1.0}, r"policy_average must be in \[0, 1\)"),
        ({"policy_delay": 0}, "policy_delay must be a positive integer"),
        ({"target_noise": -0.1}, "target_noise must be a number >= 0"),
        ({"scenario": "nowhere_vs_nobody"}, "unknown scenario 'nowhere_vs_nobody'"),
        ({"scenario": "missing/file.toml"}, "does not exist"),
    ],
)
def test_validation_errors(overrides, pattern):
    with pytest.raises(ConfigError, match=pattern):
        C.apply_overrides(TrainConfig(), overrides)


def test_validation_collects_all_problems_and_catches_hand_built_configs():
    with pytest.raises(ConfigError, match=r"gamma.*tau"):
        C.apply_overrides(TrainConfig(), {"gamma": 2.0, "tau": 0.0})
    with pytest.raises(ConfigError, match="key 'hidden' must be an integer"):
        C.validate(TrainConfig(hidden="64"))  # type: ignore[arg-type]


def test_apply_overrides_returns_new_config_and_accepts_kebab_keys():
    cfg = TrainConfig()
    new = C.apply_overrides(cfg, {"ou-sigma": 0.3, "seed": 3})
    assert (new.ou_sigma, new.seed) == (0.3, 3)
    assert (cfg.ou_sigma, cfg.seed) == (0.05, 0)
    assert (cfg.policy_choice, cfg.average_restart) == ("better", 0.0)  # hypothesis 24 of docs/training.md
    assert C.from_dict({"hidden": 16}).hidden == 16


def test_the_shipped_scenario_configs_load_and_validate():
    from pathlib import Path

    files = sorted((Path(__file__).parent.parent / "configs").glob("*.toml"))
    assert files, "configs/ holds the per-scenario settings docs/training.md trains with"
    for path in files:
        cfg = C.load_toml(path)
        C.validate(cfg)
        assert cfg.scenario == path.stem, f"{path.name} trains {cfg.scenario}"
    assert C.load_toml(Path(__file__).parent.parent / "configs" / "5m_vs_5m.toml").actor_lr == 0.0005
