"""Config loading, overrides, validation, and the one-line errors of bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from pacman_rl import cli
from pacman_rl.config import CONFIG_DIR, ConfigError, load_config
from pacman_rl.sim.scene import AssetError, build_model


def test_base_and_cell_configs_load():
    base = load_config("base.yaml")
    assert base.env.num_envs == 8192 and base.sim.substeps == 4
    cell = load_config("none_state")  # bare name, no suffix
    assert cell.env.perception == "state" and cell.env.barrier == "none"
    assert load_config(CONFIG_DIR / "none_state.yaml") == cell  # a path works too


def test_every_grid_cell_has_a_config():
    for barrier in ("none", "link_cbf", "joint_cbf"):
        for short, mode in (("state", "state"), ("fixedcam", "fixed_camera"), ("gimbal", "gimbal")):
            cfg = load_config(f"{barrier}_{short}.yaml")
            assert (cfg.env.barrier, cfg.env.perception) == (barrier, mode)
            assert cfg.env.num_envs == 8192  # everything else from base.yaml


def test_overrides_apply_with_types():
    cfg = load_config("none_state.yaml", ["device=cpu", "env.num_envs=8", "env.throws.radius=[0.08, 0.1]",
                                          "env.rewards.fall=-100", "train.max_minutes=1e-6"])
    assert cfg.device == "cpu" and cfg.env.num_envs == 8
    assert cfg.train.max_minutes == 1e-6  # YAML reads "1e-6" as a string; a float field accepts it
    assert cfg.env.throws.radius == (0.08, 0.1)
    assert cfg.env.rewards.fall == -100.0


@pytest.mark.parametrize("override, words", [
    ("env.num_envz=8", "unknown key 'env.num_envz'"),
    ("env.num_envs=many", "env.num_envs: expected int"),
    ("train.max_minutes=soon", "train.max_minutes: expected float"),
    ("env.perception=lidar", "env.perception: expected one of state|fixed_camera|gimbal"),
    ("env.throws.radius=0.1", "env.throws.radius: expected a pair"),
    ("sim.self_collision=3", "sim.self_collision: expected bool"),
    ("env.throws.distance=[3, 2]", "env.throws.distance: low 3.0 > high 2.0"),
    ("env=3", "env: expected a mapping"),
])
def test_bad_overrides_name_the_key(override, words):
    with pytest.raises(ConfigError) as err:
        load_config("base.yaml", [override])
    message = str(err.value)
    assert words in message and "\n" not in message


def test_bad_files(tmp_path: Path):
    with pytest.raises(ConfigError, match="config file not found: nope.yaml"):
        load_config("nope.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("env:\n  num_envs: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)
    orphan = tmp_path / "orphan.yaml"
    orphan.write_text("defaults: missing_parent.yaml\n")
    with pytest.raises(ConfigError, match="defaults file not found"):
        load_config(orphan)
    typo = tmp_path / "typo.yaml"
    typo.write_text(f"defaults: {CONFIG_DIR / 'base.yaml'}\nenv:\n  rewards:\n    fal: -1\n")
    with pytest.raises(ConfigError, match=r"typo.yaml: unknown key 'env.rewards.fal'"):
        load_config(typo)


def test_missing_asset_is_one_line(tmp_path: Path):
    with pytest.raises(AssetError) as err:
        build_model(xml=tmp_path / "g1.xml")
    assert "robot asset not found" in str(err.value) and "\n" not in str(err.value)
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body name='pelvis'><bogus/></body></worldbody></mujoco>")
    with pytest.raises(AssetError) as err:
        build_model(xml=bad)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("entry", [cli.train_main, cli.eval_main, cli.play_main])
def test_console_scripts_answer_help(entry, capsys):
    with pytest.raises(SystemExit) as exit_:
        entry(["--help"])
    assert exit_.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_cli_reports_bad_config_in_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.train_main(["--config", "base.yaml", "--set", "env.bogus=1"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "unknown key 'env.bogus'" in err and "\n" not in err


def test_a_binary_file_given_as_the_config_is_one_line_naming_it(tmp_path, capsys):
    """A checkpoint (say) passed as ``--config``: one line naming the file, not a
    UnicodeDecodeError that names none."""
    binary = tmp_path / "latest.pt"
    binary.write_bytes(b"PK\x03\x04\x14\x00\x80\xff\x00 not text")
    with pytest.raises(ConfigError, match=r"latest.pt: not a YAML config \(a binary file: byte 6 is not UTF-8"):
        load_config(binary)
    with pytest.raises(SystemExit) as exit_:
        cli.train_main(["--config", str(binary), "--run-dir", str(tmp_path / "run")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {binary.resolve()}: not a YAML config (a binary file: byte 6 is not UTF-8 text)", err
    assert not (tmp_path / "run").exists()


def test_module_entry_runs_the_console_scripts():
    """``python -m pacman_rl train|eval|play``: for machines that run the project from source."""
    import subprocess
    import sys

    ok = subprocess.run([sys.executable, "-m", "pacman_rl", "eval", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "usage: pacman-eval" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "pacman_rl", "fly"], capture_output=True, text=True)
    assert bad.returncode != 0 and "usage: python -m pacman_rl {train|eval|play}" in bad.stderr


def test_every_gpu_plan_line_loads():
    """Each run of ``scripts/plans/*.txt`` (NAME CONFIG [KEY=VALUE ...] [from=FILE] [src=DIR]) names a
    config that loads with its overrides, and its ``from=`` resume file is in the repository."""
    from pacman_rl import PROJECT_ROOT

    runs = 0
    for plan in sorted((PROJECT_ROOT / "scripts" / "plans").glob("*.txt")):
        for line in plan.read_text().splitlines():
            if not line.strip() or line.startswith("#"):
                continue
            _name, config, *rest = line.split()
            sets = [kv for kv in rest if not kv.startswith(("from=", "src="))]
            load_config(config, sets)
            for kv in rest:
                if kv.startswith("from="):
                    assert (PROJECT_ROOT / kv.removeprefix("from=")).is_file(), f"{plan.name}: {kv}"
            runs += 1
    assert runs >= 10
