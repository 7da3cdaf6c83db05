"""A run remembers itself: its record (``config.yaml``), the resume command a stop prints (pasted as
printed, for PPO, SAC and DAgger), the one line that names what an explicit config changes, a run
abandoned before its first checkpoint leaving nothing, and how many checkpoints a run keeps.

Ctrl-C is a real SIGINT to this process, sent from inside the env's step (``_interrupt_at``), so
where it lands does not depend on the machine's speed."""

from __future__ import annotations

import csv
import os
import re
import shlex
import signal
import time

import pytest
import torch

from pacman_rl import PROJECT_ROOT
from pacman_rl.cli import train_main
from pacman_rl.config import load_config
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.rl.checkpoint import model_files, prune_checkpoints, read_checkpoint
from pacman_rl.rl.train import train

SMALL = ["train.actor_hidden_dims=[16]", "train.critic_hidden_dims=[16]", "train.amp.hidden_dims=[16]"]
PPO = ["env.num_envs=8", "train.ppo.num_steps_per_env=2", *SMALL]
SAC = ["env.num_envs=8", "train.algorithm=sac", "train.sac.num_steps_per_env=2", "train.sac.updates_per_step=1",
       "train.sac.batch_size=16", "train.sac.replay_per_world=16", "train.sac.num_warmup_transitions=32", *SMALL]
TEACHER = PROJECT_ROOT / "policies" / "link_cbf_state" / "export"


def _interrupt_at(monkeypatch, step: int, signals: int = 1) -> None:
    """Ctrl-C ``signals`` times at the ``step``-th env step from now (SIGINT to this process)."""
    original, calls = DodgeEnv.step, [0]

    def step_and_interrupt(self, actions):
        calls[0] += 1
        if calls[0] == step:
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler runs before the next signal is sent
        return original(self, actions)

    monkeypatch.setattr(DodgeEnv, "step", step_and_interrupt)


def _stop_and_paste(monkeypatch, capsys, argv: list[str], iterations: int) -> tuple[str, str]:
    """Start ``pacman-train argv``, Ctrl-C it in its first iteration, then run the command it
    printed, as printed: both outputs."""
    _interrupt_at(monkeypatch, 1)
    with pytest.raises(SystemExit) as exit_:
        train_main(argv)
    assert exit_.value.code == 130  # saved, but stopped by a Ctrl-C
    first = capsys.readouterr().out
    match = re.search(r"stopped after iteration 1; resume with: (.*)", first)
    assert match, first
    pasted = shlex.split(match.group(1))
    assert pasted[0] == "pacman-train" and "--config" not in pasted and "--set" not in pasted, pasted
    monkeypatch.undo()
    train_main(pasted[1:])
    return first, capsys.readouterr().out


@pytest.mark.parametrize("learner", ["sac", "dagger"])
def test_the_printed_command_continues_a_sac_and_a_dagger_run(learner, tmp_path, monkeypatch, capsys):
    """No --config on resume: the run's learner, world count, sizes and budget come back from its
    record; DAgger's imitation loss is on the console and in ``curve.csv``."""
    run = tmp_path / "run"
    if learner == "sac":
        argv = ["--config", "link_cbf_state.yaml", "--set", *SAC, "train.max_iterations=3"]
    else:
        argv = ["--config", "link_cbf_fixedcam.yaml", "--set", "env.num_envs=8", "train.distill.num_steps_per_env=2",
                "train.actor_hidden_dims=[16]", f"train.distill.teacher={TEACHER}", "train.max_iterations=3"]
    first, second = _stop_and_paste(monkeypatch, capsys, [*argv, "--run-dir", str(run)], 3)
    assert f"{learner.upper()} on cpu" in first and "resumed" in second, second
    assert ", 8 worlds," in second and "changed against" not in second, second
    saved = torch.load(run / "latest.pt", weights_only=False)
    assert saved["iter"] + 1 == 3 and saved["counters"]["env_steps"] == 3 * 8 * 2
    assert saved["pacman_config"]["env"]["num_envs"] == 8
    meta = (run / "export" / "policy.json").read_text()
    assert f'"algorithm": "{learner}"' in meta
    if learner == "sac":
        assert saved["num_critic_updates"] > 0
        assert "SAC: the replay is not saved with a checkpoint; it refills" in second  # no silent warm-up
    else:
        lines = [line for line in first.splitlines() + second.splitlines() if line.startswith("iteration ")]
        assert len(lines) == 3 and all(re.search(r"  imitation loss \d+\.\d{4}  ", line) for line in lines), lines
        rows = list(csv.DictReader(open(run / "curve.csv")))
        assert len(rows) == 3 and all(float(r["behavior_loss"]) > 0 for r in rows)


def test_the_run_records_its_config_and_names_what_an_explicit_config_changes(tmp_path, monkeypatch, capsys):
    """``RUN/config.yaml`` is the resolved config (loadable as a config) headed by the command
    that started it; resuming with --set or with the config file again names each change, from what
    to what, in one line (here the 64 CPU worlds an 8-world run would silently have gone on at)."""
    run = tmp_path / "run"
    train("link_cbf_state.yaml", [*PPO, "train.max_iterations=1"], run_dir=str(run))
    record = run / "config.yaml"
    text = record.read_text()
    assert "--set env.num_envs=8 train.ppo.num_steps_per_env=2" in text
    assert f"# Started from {PROJECT_ROOT / 'configs' / 'link_cbf_state.yaml'}" in text
    assert load_config(record).env.num_envs == 8 and load_config(record).train.actor_hidden_dims == (16,)
    capsys.readouterr()
    train(None, ["train.max_iterations=2"], resume=str(run / "latest.pt"))  # no --config, no --run-dir
    out = capsys.readouterr().out
    assert f"changed against {record}: train.max_iterations 1 → 2\n" in out, out
    assert torch.load(run / "latest.pt", weights_only=False)["iter"] == 1  # it went on in the same directory
    train("link_cbf_state.yaml", ["train.ppo.num_steps_per_env=2", *SMALL, "train.max_iterations=3"],
          resume=str(run / "latest.pt"))
    out = capsys.readouterr().out
    changed = [line for line in out.splitlines() if line.startswith("changed against")]
    assert changed == [f"changed against {record}: env.num_envs 8 → 64; train.max_iterations 2 → 3"], out
    assert "[changed: env.num_envs 8 → 64; train.max_iterations 2 → 3]" in record.read_text()
    assert "Started from" in record.read_text() and len(re.findall(r"^#   ", record.read_text(), re.M)) == 3


def test_a_run_abandoned_before_its_first_checkpoint_leaves_nothing(tmp_path, monkeypatch, capsys):
    """A second Ctrl-C before any checkpoint: one line, exit code 130, no run directory left (so
    the same command starts again); a folder that holds a run without a checkpoint (a killed run)
    offers --force, not a --resume of a latest.pt that does not exist."""
    run = tmp_path / "run"
    argv = ["--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set", *PPO, "train.max_iterations=5"]
    _interrupt_at(monkeypatch, 1, signals=2)
    with pytest.raises(SystemExit) as exit_:
        train_main(argv)
    assert exit_.value.code == 130
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2] == "stopping after this iteration (Ctrl-C again abandons it)", lines
    assert lines[-1] == (f"abandoned iteration 1 before the first checkpoint: nothing was saved, and run directory "
                         f"{run} is removed")
    assert not run.exists()
    run.mkdir()
    (run / "config.yaml").write_text("device: cpu\n")  # what a killed run leaves
    with pytest.raises(FileExistsError, match=r"holds a run that saved no checkpoint: pass --force") as err:
        train("link_cbf_state.yaml", [*PPO, "train.max_iterations=1"], run_dir=str(run))
    assert "--resume" not in str(err.value)
    train("link_cbf_state.yaml", [*PPO, "train.max_iterations=1"], run_dir=str(run), force=True)
    assert (run / "latest.pt").is_file()


def test_a_second_ctrl_c_saves_the_last_finished_iteration(tmp_path, monkeypatch, capsys):
    """Ctrl-C in iteration 3 of a run that saves every 1000, and again once its update has changed
    the weights: iteration 3 is abandoned, but the two finished ones are not lost: ``model_2.pt``,
    ``latest.pt``, ``resume.pt`` and the export of iteration 2 (not of the abandoned update) are
    written (through temporary names), exit code 130, and the printed command resumes from
    iteration 2."""
    from pacman_rl.rl.runner import PacmanRunner

    run = tmp_path / "run"
    argv = ["--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set", *PPO, "train.max_iterations=5",
            "train.save_interval=1000"]
    _interrupt_at(monkeypatch, 5)  # 2 steps per iteration: the first step of iteration 3
    log = PacmanRunner._log

    def interrupt_after_the_update(self, *args, **kwargs):
        if self.under_way == 3:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        return log(self, *args, **kwargs)

    monkeypatch.setattr(PacmanRunner, "_log", interrupt_after_the_update)
    with pytest.raises(SystemExit) as exit_:
        train_main(argv)
    assert exit_.value.code == 130
    lines = capsys.readouterr().out.splitlines()
    assert lines[-3].startswith("stopping after this iteration") and lines[-2].startswith("saved model_2.pt"), lines
    assert lines[-1] == (f"abandoned iteration 3 (not saved); latest.pt holds iteration 2; resume with: "
                         f"pacman-train --resume {run / 'latest.pt'}"), lines
    assert sorted(p.name for p in run.glob("*.pt")) == ["latest.pt", "model_2.pt", "resume.pt"]
    assert not list(run.rglob("*.tmp"))
    saved = torch.load(run / "latest.pt", weights_only=False)
    assert saved["iter"] == 1 and saved["counters"]["env_steps"] == 2 * 8 * 2
    assert '"iterations": 2' in (run / "export" / "policy.json").read_text()
    export = torch.jit.load(str(run / "export" / "policy.pt")).state_dict()  # the export is of iteration 2 too
    for name, value in export.items():
        assert torch.equal(value, saved["actor_state_dict"][name]), name
    assert read_checkpoint(run / "resume.pt")["iter"] == 1  # resume.pt belongs with that export
    rows = list(csv.DictReader(open(run / "curve.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    monkeypatch.undo()
    train_main(["--resume", str(run / "latest.pt"), "--set", "train.max_iterations=3"])
    assert "resumed" in capsys.readouterr().out and torch.load(run / "latest.pt", weights_only=False)["iter"] == 2


def test_a_run_keeps_the_newest_checkpoints(tmp_path, capsys):
    """6 iterations saved after each: ``train.keep_checkpoints`` (2) ``model_<n>.pt`` with their
    exports, and ``latest.pt`` (a link to the newest), so at most K + 1 checkpoint files; the run
    says so at its first save. A run resumed from an older checkpoint keeps what it writes now."""
    run = tmp_path / "run"
    train("none_state.yaml", ["env.num_envs=2", "train.ppo.num_steps_per_env=2", "train.amp=false", *SMALL,
                              "train.save_interval=1", "train.max_iterations=6"], run_dir=str(run))
    out = capsys.readouterr().out
    keep = load_config("none_state.yaml").train.keep_checkpoints
    assert keep == 2
    assert re.search(r"saved model_1\.pt \([\d.]+ MB\); the run keeps the newest 2 model_<n>\.pt "
                     r"\(train\.keep_checkpoints\), latest\.pt and resume\.pt: about \d+ MB", out), out
    checkpoints = sorted(p.name for p in run.glob("*.pt") if p.name != "resume.pt")
    assert checkpoints == ["latest.pt", "model_5.pt", "model_6.pt"] and len(checkpoints) <= keep + 1
    assert sorted(p.name for p in (run / "export").glob("model_*")) == ["model_5", "model_6"]
    assert os.path.samefile(run / "latest.pt", run / "model_6.pt")
    # a run resumed from an older checkpoint (model_2) writes model_3, model_4: those stay
    now = time.time()
    for name, age in (("model_5.pt", 30), ("model_6.pt", 20), ("model_3.pt", 10)):
        (run / name).touch()
        os.utime(run / name, (now - age, now - age))
    (run / "model_4.pt").write_bytes(b"x")
    assert sorted(p.name for p in prune_checkpoints(run, keep, run / "model_4.pt")) == ["model_5.pt", "model_6.pt"]
    assert [p.name for p in model_files(run)] == ["model_3.pt", "model_4.pt"]
    assert torch.load(run / "latest.pt", weights_only=False)["iter"] == 5  # the link outlives model_6.pt
