"""Every path a command will write or read is checked before it does any work: a clear one-line error
that names the problem, and nothing created on the way (no folder, no run directory, no service)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bicnet import cli
from bicnet import config as cfgmod

SCENARIO = (Path(__file__).parents[1] / "combat" / "scenarios" / "3m_vs_1sz.toml").read_text()


def fails(capsys, *argv) -> str:
    """Run ``bicnet argv``: it must exit 2 with one error line, no traceback; the line."""
    assert cli.main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"bicnet {argv[0]}: error: "), err
    return err


@pytest.fixture
def no_episode(monkeypatch):
    """The episode must not start: a bad output path is found before the simulation."""
    import bicnet.recording

    def refuse(*args, **kwargs):
        raise AssertionError("the episode started before the output path was checked")

    monkeypatch.setattr(bicnet.recording, "CombatEnv", refuse)


def test_record_refuses_a_directory(tmp_path, capsys, no_episode):
    err = fails(capsys, "record", "--scenario", "3m_vs_1sz", "--out", tmp_path)
    assert f"--out {tmp_path}: is a directory; give a file name" in err


def test_record_refuses_a_folder_that_does_not_exist_and_creates_none(tmp_path, capsys, no_episode):
    err = fails(capsys, "record", "--scenario", "3m_vs_1sz", "--out", tmp_path / "missing" / "dir" / "x.gif")
    assert f"the folder {tmp_path / 'missing' / 'dir'} does not exist" in err
    assert not (tmp_path / "missing").exists()


def test_record_refuses_an_unwritable_place(capsys, no_episode):
    if not Path("/proc").is_dir():
        pytest.skip("needs Linux's /proc, a folder nobody can create files in")
    err = fails(capsys, "record", "--scenario", "3m_vs_1sz", "--out", "/proc/x.gif")
    assert "--out /proc/x.gif: not writable" in err


def test_record_refuses_another_format(tmp_path, capsys, no_episode):
    err = fails(capsys, "record", "--scenario", "3m_vs_1sz", "--out", tmp_path / "x.png")
    assert "the file is written as GIF, so its name must end in .gif" in err
    assert list(tmp_path.iterdir()) == []


def test_record_of_a_checkpoint_checks_the_output_before_loading_it(tmp_path, capsys, no_episode):
    err = fails(capsys, "record", "--checkpoint", tmp_path / "nothing_here.pt", "--out", tmp_path / "no" / "x.gif")
    assert "does not exist" in err and "--out" in err  # the output first, then the checkpoint


def test_eval_table_checks_its_png_before_the_games(tmp_path, capsys, monkeypatch):
    import experiments.evaluate

    monkeypatch.setattr(experiments.evaluate, "rule_table", lambda *a, **k: pytest.fail("the games started"))
    err = fails(capsys, "eval", "--table", "rule", "--png", tmp_path / "missing" / "grid.png")
    assert "--png" in err and "does not exist" in err and not (tmp_path / "missing").exists()


def test_guess_checks_its_plot_before_training(tmp_path, capsys):
    err = fails(capsys, "guess", "--agents", "3", "--plot", tmp_path)
    assert f"--plot {tmp_path}: is a directory" in err


@pytest.fixture
def typo_scenario(tmp_path) -> Path:
    path = tmp_path / "typo.toml"
    path.write_text(SCENARIO.replace('x = 220', 'cout = 3\nx = 220'))
    return path


def test_up_refuses_a_scenario_file_with_a_typo_before_anything_starts(tmp_path, capsys, typo_scenario):
    err = fails(capsys, "up", "--scenario", typo_scenario, "--run-dir", tmp_path / "run")
    assert "'ours.groups[0].cout': unknown field" in err
    assert not (tmp_path / "run").exists()  # no run directory, no Redis, no MLflow


def test_train_refuses_a_scenario_file_with_a_typo_before_anything_starts(tmp_path, capsys, typo_scenario):
    err = fails(capsys, "train", "--serial", "--scenario", typo_scenario, "--run-dir", tmp_path / "run")
    assert "unknown field" in err and not (tmp_path / "run").exists()


def test_up_refuses_a_run_dir_that_is_a_file(tmp_path, capsys):
    (tmp_path / "run").write_text("not a directory")
    err = fails(capsys, "up", "--scenario", "3m_vs_1sz", "--run-dir", tmp_path / "run")
    assert "--run-dir" in err and "is a file, not a directory" in err


def test_a_scenario_file_is_kept_in_the_config_as_an_absolute_path(tmp_path, monkeypatch):
    """A run resumed from another working directory still finds its scenario."""
    (tmp_path / "duel.toml").write_text(SCENARIO)
    monkeypatch.chdir(tmp_path)
    cfg = cfgmod.from_dict({"scenario": "duel.toml", "run_dir": "run"})
    assert cfg.scenario == str(tmp_path / "duel.toml")
    cfgmod.save(cfg, tmp_path / "config.toml")
    monkeypatch.chdir("/")
    assert cfgmod.load_toml(tmp_path / "config.toml").scenario == str(tmp_path / "duel.toml")
