"""A new user's first hour on a CPU machine: honest defaults, progress, overrides that add up,
interruption that keeps the work, one-line errors, quiet start-up, pinned installs."""

from __future__ import annotations

import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tomllib

import pytest
import torch
from conftest import run_cli

from pacman_rl import PROJECT_ROOT, cli
from pacman_rl.config import ConfigError, load_config
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.rl.train import CPU_WORLDS, train

TINY = ["train.ppo.num_steps_per_env=2", "train.max_iterations=1", "train.actor_hidden_dims=[16]",
        "train.critic_hidden_dims=[16]", "train.amp=false"]
TRAIN = [shutil.which("pacman-train") or "pacman-train"]
QUIET_ENV = dict(os.environ, OMP_NUM_THREADS="1")


def _ctrl_c_as_from_a_terminal():
    """Popen ``preexec_fn``: SIGINT at its default in the child, so that Python installs its Ctrl-C
    handler there. A test run started as a background job (``pytest &`` in a script) ignores
    SIGINT, and a child would inherit that and never see the test's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_cpu_default_is_a_cpu_sized_world_count(tmp_path, capsys):
    train("link_cbf_state.yaml", TINY, run_dir=str(tmp_path / "auto"))
    lines = capsys.readouterr().out.splitlines()
    assert re.fullmatch(rf"pacman-train link_cbf_state.yaml: PPO on cpu \(CPU, \d+ torch threads\), {CPU_WORLDS} "
                        rf"worlds, run directory {re.escape(str(tmp_path / 'auto'))}", lines[0]), lines[0]
    assert lines[1].startswith("no CUDA device: training on the CPU with 64 worlds")
    train("link_cbf_state.yaml", [*TINY, "env.num_envs=6"], run_dir=str(tmp_path / "chosen"))
    assert "torch threads), 6 worlds" in capsys.readouterr().out  # the user's choice stands


def test_progress_lines_inside_long_phases(tmp_path, capsys, monkeypatch):
    """The loop names every phase (each collection step, the learning) to the progress reporter,
    which prints a line once a phase has lasted ``every_s`` (a fake clock here: no test depends on
    the machine's speed); the benchmark prints its own."""
    from pacman_rl.eval.benchmark import evaluate
    from pacman_rl.eval.trials import Progress
    from pacman_rl.rl import train as T

    phases, notes = [], {}
    monkeypatch.setattr(T._Progress, "set", lambda self, phase, note="": phases.append(phase) or notes.update(
        {phase: note} if note else {}))
    train("none_state.yaml", [*TINY, "env.num_envs=4", "train.ppo.num_steps_per_env=4", "train.max_iterations=2"],
          run_dir=str(tmp_path / "r"))
    assert phases == ["building the environment", None,
                      *(f"iteration 1/2: collecting, step {k}/4" for k in range(1, 5)), "iteration 1/2: learning", None,
                      *(f"iteration 2/2: collecting, step {k}/4" for k in range(1, 5)), "iteration 2/2: learning", None]
    # the first-build note goes where Warp compiles: building, and the first env step's kernels in the first
    # collection step (unless the build's lines showed it already)
    assert notes == {"building the environment": T.BUILD_NOTE, "iteration 1/2: collecting, step 1/4": T.BUILD_NOTE}
    monkeypatch.undo()
    clock = [100.0]
    progress = T._Progress(10.0, clock=lambda: clock[0])
    progress.set("iteration 3/9: learning")
    clock[0] += 9.0
    assert progress.poll() is None  # not long enough yet
    clock[0] += 2.0
    assert progress.poll() == "  iteration 3/9: learning, 11 s so far"
    clock[0] += 5.0
    assert progress.poll() is None  # at most one line every 10 s
    clock[0] += 5.0
    assert progress.poll() == "  iteration 3/9: learning, 21 s so far"
    progress.set(None)
    clock[0] += 60.0
    assert progress.poll() is None  # between phases: nothing
    progress.set("building the environment", "a first run compiles Warp's kernels")
    clock[0] += 11.0
    assert progress.poll() == "  building the environment, 11 s so far (a first run compiles Warp's kernels)"
    clock[0] += 10.0
    assert progress.poll() == "  building the environment, 21 s so far"  # the note once
    assert progress.unshown("a first run compiles Warp's kernels") == ""  # shown: the next phase goes without
    progress.set("iteration 1/9: collecting, step 1/24")
    assert progress.unshown("a first run compiles Warp's kernels") == "a first run compiles Warp's kernels"
    capsys.readouterr()
    monkeypatch.setattr(Progress, "every_s", 0.0)
    evaluate("statue", throws_n=4, device="cpu")
    assert re.search(r"reset regime: \d+/568 world-steps \(throws 1–4 of 4\), ETA \d+ s", capsys.readouterr().out)


def test_overrides_accumulate_and_name_themselves():
    from pacman_rl.cli import train_parser

    args = train_parser().parse_args(["--config", "x", "--set", "env.num_envs=16", "--set", "device=cpu",
                                      "train.seed=1"])
    assert args.set == ["env.num_envs=16", "device=cpu", "train.seed=1"]
    cfg = load_config("link_cbf_state.yaml", ["env.num_envs=16", "device=cpu", "env.num_envs=32"])
    assert (cfg.env.num_envs, cfg.device) == (32, "cpu")  # all applied, a later one wins
    with pytest.raises(ConfigError,
                       match=r"^--set env.reference_init=2: env.reference_init = 2.0 must be in \[0, 1\]$"):
        load_config("link_cbf_state.yaml", ["env.reference_init=2"])


@pytest.mark.long
def test_sigint_saves_and_the_printed_command_resumes(tmp_path, capsys):
    """A real SIGINT to ``pacman-train``: it stops after the iteration, saves, and prints a command
    that, pasted as printed (no --config, no --set), continues the same run: its 8 worlds, its
    settings, up to its max_iterations. About 20 s: the interrupted run is a process of its own (a
    real signal), with its own imports and environment."""
    run = tmp_path / "run"
    sets = ["env.num_envs=8", "train.ppo.num_steps_per_env=8", "train.max_iterations=3", "train.save_interval=1000",
            "train.actor_hidden_dims=[32]", "train.critic_hidden_dims=[32]", "train.amp.hidden_dims=[32]"]
    proc = subprocess.Popen([*TRAIN, "--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set", *sets],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=QUIET_ENV,
                            preexec_fn=_ctrl_c_as_from_a_terminal)
    seen = []
    for line in proc.stdout:  # wait until an iteration has finished, then interrupt
        seen.append(line)
        if line.startswith("iteration 1/3"):
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=300)
    out = "".join(seen) + rest
    assert proc.returncode == 130, out[-2000:]  # saved, but stopped by a Ctrl-C: a script's `&&` stops too
    assert "stopping after this iteration" in out, out[-2000:]
    match = re.search(r"stopped after iteration (\d+); resume with: (.*)", out)
    assert match and "Traceback" not in out, out[-2000:]
    stopped = int(match.group(1))
    assert stopped < 3 and match.group(2) == f"pacman-train --resume {run / 'latest.pt'}"
    assert (run / "latest.pt").is_file() and (run / "resume.pt").is_file() and (run / "config.yaml").is_file()
    saved = torch.load(run / "latest.pt", weights_only=False)
    assert saved["iter"] + 1 == stopped and saved["counters"]["env_steps"] == stopped * 64
    assert (run / f"model_{stopped}.pt").is_file()
    # the run directory is now taken; the printed command continues it (both in this process: what
    # they decide and print is the command's, the Ctrl-C above needed a process of its own)
    again = run_cli(capsys, "train", "--config", "link_cbf_state.yaml", "--run-dir", run)
    assert again.returncode == 2 and f"already holds a run: pass --resume {run / 'latest.pt'}" in again.stderr
    pasted = shlex.split(match.group(2))
    assert pasted[0] == "pacman-train"
    done = run_cli(capsys, "train", *pasted[1:])
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert f"resumed {run / 'latest.pt'}: {stopped} iterations done, {stopped * 64:,} env steps so far" in done.stdout
    assert ", 8 worlds, run directory" in done.stdout and "changed against" not in done.stdout
    final = torch.load(run / "latest.pt", weights_only=False)
    assert final["iter"] + 1 == 3 and final["counters"]["env_steps"] == 3 * 64


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pacman_rl", *args], capture_output=True, text=True, env=QUIET_ENV,
                          cwd=PROJECT_ROOT, timeout=600)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A state cell and a camera cell, one tiny iteration each."""
    out = tmp_path_factory.mktemp("exported")
    train("link_cbf_state.yaml", [*TINY, "device=cpu", "env.num_envs=2"], run_dir=str(out / "state"))
    train("link_cbf_fixedcam.yaml", [*TINY, "device=cpu", "env.num_envs=2"], run_dir=str(out / "camera"))
    yield out
    shutil.rmtree(out, ignore_errors=True)  # module-scoped: pytest's retention policy keeps it otherwise


def _one_line_error(proc, *words):
    assert proc.returncode == 2, proc.stdout[-1000:] + proc.stderr[-1000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_bad_files_and_numbers_are_one_line_errors(exported, tmp_path, capsys):
    def here(*args):
        return run_cli(capsys, *args)

    broken = tmp_path / "broken"
    shutil.copytree(exported / "state" / "export", broken)
    data = (broken / "policy.pt").read_bytes()
    (broken / "policy.pt").write_bytes(data[: len(data) // 2])
    _one_line_error(here("eval", "--policy", str(broken), "--throws", "2", "--device", "cpu"),
                    "cannot load policy", "truncated")
    half = tmp_path / "latest.pt"
    half.write_bytes((exported / "state" / "latest.pt").read_bytes()[:1000])
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "r1"), "--resume",
                         str(half), "--set", "device=cpu", "env.num_envs=2", *TINY), "cannot read checkpoint")
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "r2"), "--resume",
                         str(exported / "camera" / "latest.pt"), "--set", "device=cpu", "env.num_envs=2", *TINY),
                    "was trained with perception 'fixed_camera', this config has 'state'")
    proc = here("eval", "--policy", "statue", "--throws", "-5")
    assert proc.returncode == 2 and "argument --throws: must be ≥ 0, got -5" in proc.stderr
    proc = here("eval", "--policy", "statue", "--throws", "0")  # 0: only a walk policy's walking regime
    assert proc.returncode == 2 and "--throws 0 is for the walking regime of a walk policy alone" in proc.stderr


def test_resume_errors_name_their_source(exported, tmp_path, capsys):
    """An export given to --resume, a checkpoint of another cell (same shapes) or learner, and a
    budget already spent: one line each, exit 2, nothing written."""

    def here(*args):
        return run_cli(capsys, *args)

    base = ["--set", "device=cpu", "env.num_envs=2", *TINY]
    state = exported / "state"
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "a"), "--resume",
                         str(state / "export" / "policy.pt"), *base),
                    "is an exported policy (TorchScript), not a training checkpoint")
    _one_line_error(here("train", "--config", "none_state.yaml", "--run-dir", str(tmp_path / "b"), "--resume",
                         str(state / "latest.pt"), *base),
                    "was trained with barrier 'link_cbf', this config has 'none'")
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "c"), "--resume",
                         str(state / "resume.pt"), *base, "train.algorithm=sac"),
                    "was trained with learner 'ppo', this config has 'sac'")
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "d"), "--resume",
                         str(state / "latest.pt"), *base), "nothing to train: the checkpoint has 1 iterations done")
    _one_line_error(here("train", "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "e"),
                         *base, "train.max_iterations=0"), "--set train.max_iterations=0", "must be ≥ 1")
    assert not any((tmp_path / d).exists() for d in "abcde")


@pytest.mark.long
def test_quiet_by_default_and_the_module_lists_its_commands():
    """A fresh ``python -m pacman_rl`` prints no library start-up messages, and lists its commands.
    About 20 s: fresh interpreters are what the test is about (start-up output), so they stay."""
    proc = _cli("eval", "--policy", "statue", "--throws", "1", "--device", "cpu")
    lines = proc.stdout.strip().splitlines()
    # the result line, after progress lines only (one comes every 10 s of a slow run)
    assert proc.returncode == 0 and lines[-1].startswith("success") and all(
        line.lstrip().startswith("reset regime:") for line in lines[:-1]), proc.stdout
    assert "Warp" not in proc.stderr and "git" not in proc.stderr.lower(), proc.stderr
    helped = _cli("--help")
    assert helped.returncode == 0 and all(w in helped.stdout for w in ("train", "eval", "play"))
    assert _cli().returncode != 0


def test_dependencies_are_bounded_and_pinned_for_ci():
    project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["dev"]
    pins = {re.split(r"==", line)[0].strip().lower()
            for line in (PROJECT_ROOT / "constraints.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")}
    for dep in deps:
        name = re.split(r"[<>=!]", dep)[0].strip().lower()
        assert "<" in dep or "==" in dep, f"{dep}: no upper bound"
        if name != "torch":  # CPU torch is installed first, from the local wheel
            assert name in pins, f"{name} is not pinned in constraints.txt"
    assert "-c constraints.txt" in (PROJECT_ROOT / ".ci" / "run").read_text()


def _cli_error(capsys, entry, *argv):
    """Run a console entry point that must fail: its one stderr line (exit code 2, no traceback)."""
    with pytest.raises(SystemExit) as exit_:
        entry(list(argv))
    assert exit_.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_play_refuses_a_policy_that_does_not_match_its_json(exported, tmp_path, capsys):
    from pacman_rl.cli import play_main

    mixed = tmp_path / "mixed"
    shutil.copytree(exported / "state" / "export", mixed)
    shutil.copy(exported / "camera" / "export" / "policy.pt", mixed / "policy.pt")  # a 960-input camera actor
    line = _cli_error(capsys, play_main, "--policy", str(mixed), "--seconds", "1", "--no-realtime")
    assert line.startswith(f"error: policy {mixed}") and "expects 960 inputs" in line and "has 390" in line, line


def test_play_on_the_g1_without_its_sdk_points_to_the_dry_run(exported, capsys):
    from pacman_rl.cli import play_main

    try:  # with the SDK installed this path would talk to a robot
        import unitree_sdk2py  # noqa: F401
        pytest.skip("unitree_sdk2py is installed")
    except ImportError:
        pass
    line = _cli_error(capsys, play_main, "--policy", str(exported / "state" / "export"), "--backend", "unitree")
    assert line.startswith("error: --backend unitree needs unitree_sdk2py") and "--dry-run" in line, line


def test_play_needs_a_positive_duration(exported, capsys):
    from pacman_rl.cli import play_main

    for seconds in ("-1", "0", "inf"):
        line = _cli_error(capsys, play_main, "--policy", str(exported / "state" / "export"), "--seconds", seconds)
        assert line == (f"error: argument --seconds: must be a finite number > 0, got {seconds} "
                        "(pacman-play --help lists the flags)")


def test_play_refuses_a_walk_policy_as_policy_and_a_dodge_policy_as_walk_policy(capsys):
    """The published walk export as --policy, a dodge export as --walk-policy: one line naming the
    flag and the cause, in the same words as pacman-eval's (``contract.check_export_role``), before
    any robot or camera starts."""
    from pacman_rl.cli import play_main

    walk = PROJECT_ROOT / "results" / "walk_cpu" / "export"
    dodge = PROJECT_ROOT / "policies" / "link_cbf_state" / "export"
    line = _cli_error(capsys, play_main, "--policy", str(walk), "--seconds", "1", "--no-realtime")
    assert line == (f"error: --policy {walk} is a walk policy (perception none, no ball in its inputs): pass it as "
                    "--walk-policy, with a dodge policy as --policy"), line
    line = _cli_error(capsys, play_main, "--policy", str(dodge), "--walk-policy", str(dodge), "--seconds", "1",
                      "--no-realtime")
    assert line == (f"error: --walk-policy {dodge} is a state dodge policy, not a walk policy (an export of "
                    "configs/walk.yaml, perception none): pass it as --policy"), line


def test_a_missing_resume_file_is_reported_before_torch(tmp_path):
    """Before torch is imported (8-36 s on a busy machine): one line, exit code 2."""
    check = ("import sys\nfrom pacman_rl.cli import train_main\ntry:\n    train_main(sys.argv[1:])\n"
             "except SystemExit as e:\n    print(e.code, 'torch' in sys.modules)\n")
    missing = tmp_path / "run" / "latest.pt"
    for args in (["--resume", str(missing)], ["--config", "link_cbf_state.yaml", "--resume", str(missing)]):
        proc = subprocess.run([sys.executable, "-c", check, *args], capture_output=True, text=True, env=QUIET_ENV)
        assert proc.stdout.strip() == "2 False", proc.stdout + proc.stderr
        assert proc.stderr.strip() == f"error: checkpoint not found: {missing}", proc.stderr
    assert not (tmp_path / "run").exists()


def test_a_key_set_twice_is_named_with_the_value_that_wins(tmp_path, capsys):
    """``--set`` items apply in order and a later one wins (a command line adds to one that sets
    defaults, as scripts/gpu_job.sh does), but not silently: one line names the winner."""
    run = tmp_path / "run"
    train("link_cbf_state.yaml", [*TINY, "device=cpu", "env.num_envs=4", "seed=3", "env.num_envs=2"],
          run_dir=str(run))
    out = capsys.readouterr().out.splitlines()
    assert ("--set env.num_envs given 2 times: env.num_envs=2 wins (the last), not env.num_envs=4") in out, out
    assert ", 2 worlds, run directory" in out[0] and not any("seed given" in line for line in out)


def test_a_bad_override_names_the_override_not_the_file(tmp_path, capsys):
    from pacman_rl.cli import train_main

    run = tmp_path / "run"
    cases = [("env.num_envz=8",
              "--set env.num_envz=8: unknown key 'env.num_envz' (valid: ball_source, barrier, barriers,"),
             ("env.num_envs=many", "--set env.num_envs=many: env.num_envs: expected int, got str 'many'"),
             ("env.throws={radius: 0.1}", "--set env.throws={radius: 0.1}: env.throws.radius: expected a pair")]
    for item, words in cases:
        line = _cli_error(capsys, train_main, "--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set", item)
        assert line.startswith(f"error: {words}"), line
    assert not run.exists()
    typo = tmp_path / "typo.yaml"  # the same mistake in a file still names the file
    typo.write_text("defaults: base.yaml\nenv:\n  num_envz: 8\n")
    (tmp_path / "base.yaml").write_text((PROJECT_ROOT / "configs" / "base.yaml").read_text())
    line = _cli_error(capsys, train_main, "--config", str(typo), "--run-dir", str(run))
    assert line.startswith(f"error: {typo.resolve()}: unknown key 'env.num_envz'"), line


def test_a_bad_barrier_lists_what_training_takes(tmp_path, capsys):
    from pacman_rl.cli import train_main

    line = _cli_error(capsys, train_main, "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "run"),
                      "--set", "env.barrier=foo")
    assert line.startswith("error: --set env.barrier=foo: env.barrier: expected one of none|link_cbf|joint_cbf "
                           "(joint_cbf_filter is evaluation-only: train joint_cbf, evaluate it with pacman-eval "
                           "--barrier-filter), got str 'foo'"), line
    assert load_config("base.yaml", ["env.barrier=joint_cbf_filter"]).env.barrier == "joint_cbf_filter"  # eval's


def test_a_failed_grid_names_its_input_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    from pacman_rl.cli import eval_main

    monkeypatch.chdir(tmp_path)
    for regime in ("both", "reset"):
        line = _cli_error(capsys, eval_main, "--grid", "nosuch/", "--regime", regime)
        assert line.startswith("error: no such folder: nosuch/"), line
    runs = tmp_path / "runs" / "none_state" / "export"  # a cell whose policy.pt is not TorchScript
    runs.mkdir(parents=True)
    (runs / "policy.json").write_text('{"format": "pacman_rl.policy/1", "perception": "state", "barrier": "none"}')
    (runs / "policy.pt").write_bytes(b"not a policy")
    line = _cli_error(capsys, eval_main, "--grid", "runs", "--regime", "reset", "--throws", "2", "--device", "cpu")
    assert line.startswith("error: cannot load policy"), line
    line = _cli_error(capsys, eval_main, "--grid", "runs", "--throws", "2", "--device", "cpu")
    assert "no walk policy export" in line and "--regime reset" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]  # no eval_grid/ left behind


def test_eval_without_a_policy_says_it_evaluates_the_statue(capsys):
    from pacman_rl.cli import eval_main

    eval_main(["--throws", "1", "--device", "cpu"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("no --policy: evaluating the statue floor") and "--policy PATH/policy.pt" in lines[0]
    assert re.match(r"success [01]/1 = ", lines[-1]), lines[-1]


def test_torch_threads_follow_the_free_cores_unless_the_user_sets_them(monkeypatch):
    """Torch's threads: the usable cores less those other processes keep busy, at least one; an
    OMP_NUM_THREADS the user set is left as it is (torch's one thread per core made a busy 2-core
    machine 3-5× slower per iteration, README "Measured speed")."""

    assert [cli.free_cores(2, busy) for busy in (0.0, 0.6, 1.4, 1.9, 7.0)] == [2, 1, 1, 1, 1]
    assert cli.free_cores(16, 3.2) == 13
    chosen = []
    monkeypatch.setattr(torch, "set_num_threads", chosen.append)
    monkeypatch.setattr(cli, "busy_cores", lambda: 1.0)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    cli._set_threads()
    assert chosen == [max(1, min(len(os.sched_getaffinity(0)), round(len(os.sched_getaffinity(0)) - 1.0)))]
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    cli._set_threads()
    assert len(chosen) == 1  # the user's choice stands


# ---------------------------------------------------------------------------- issue 28: what trips a new user

SMALL = ["train.actor_hidden_dims=[16]", "train.critic_hidden_dims=[16]", "train.amp.hidden_dims=[16]"]


def test_sac_on_a_cpu_is_cpu_sized_and_says_its_phases(tmp_path, capsys, monkeypatch):
    """SAC where nothing sized it, on a CPU: it takes the CPU sizes and says so, announces its
    warm-up and when updates begin, and its console lines fit an 80-column terminal (a log file
    keeps them whole); GPU-sized settings a user chose on a CPU draw a suggestion instead."""
    from pacman_rl.rl.learners import cpu_sizing_hint

    monkeypatch.setenv("COLUMNS", "80")
    run = tmp_path / "run"
    train("link_cbf_state.yaml", ["train.algorithm=sac", "env.num_envs=8", "train.sac.num_steps_per_env=2",
                                  "train.sac.num_warmup_transitions=32", "train.max_iterations=3", *SMALL],
          run_dir=str(run))
    out = capsys.readouterr().out.splitlines()
    assert ("SAC on the CPU: CPU-sized train.sac.batch_size=512 train.sac.updates_per_step=2 instead of the "
            "GPU-sized defaults (set them to choose)") in out, out
    assert ("SAC warm-up: random actions and no updates until the replay holds 32 transitions (iteration 1); the "
            "ETA counts the learning iterations once one has run") in out, out
    done = "SAC warm-up done: updates began in iteration 2 (4 gradient steps of 512 transitions per iteration)"
    assert done in out
    second = next(k for k, line in enumerate(out) if line.startswith("iteration 2/3"))
    assert out[second - 1] == done, out  # said in order: just before its iteration's line
    lines = [line for line in out if line.startswith("iteration ")]
    assert lines[0].startswith("iteration 1/3  SAC warm-up  ") and "ETA – (the next iteration learns)" in lines[0]
    assert re.search(r"ETA \d+:\d\d( \(max_iterations\))?$", lines[1]) and "warm-up" not in lines[1], lines
    assert all(len(line) <= 80 for line in out if not line.startswith(("pacman-train", "saved", "SAC"))), out
    saved = torch.load(run / "latest.pt", weights_only=False)["pacman_config"]["train"]["sac"]
    assert (saved["batch_size"], saved["updates_per_step"]) == (512, 2)
    assert "[chosen by pacman-train: env.num_envs" not in (run / "config.yaml").read_text()  # the user chose 8
    assert "train.sac.batch_size=512 train.sac.updates_per_step=2]" in (run / "config.yaml").read_text()
    hint = cpu_sizing_hint(load_config("link_cbf_state.yaml", ["train.algorithm=sac", "train.sac.batch_size=4096"]))
    assert hint.endswith("CPU-sized: --set train.sac.batch_size=512 train.sac.updates_per_step=2"), hint


def test_the_eta_is_phase_by_phase_from_recent_iterations_and_the_line_fits():
    """Fast warm-up iterations do not make the learning ETA (48 min that became 153 h), one slow
    iteration does not swing it, and a line too wide for the terminal loses its least important
    parts first."""
    from pacman_rl.rl.console import IterationClock, fit_line

    clock = IterationClock()
    for _ in range(5):
        clock.add("warm-up", 0.15)
    assert clock.eta({"warm-up": 2, "learning": 100}) is None  # learning's speed is not known yet
    assert clock.eta({"warm-up": 2, "learning": 0}) == pytest.approx(0.3)
    for t in (30.0, 27.0, 33.0, 31.0, 90.0):  # one slow iteration (a checkpoint, say)
        clock.add("learning", t)
    assert clock.eta({"warm-up": 0, "learning": 10}) == pytest.approx(310.0)  # the median, not 90 × 10
    parts = [[(0, "iteration 12/20000")], [(0, "1,234 steps/s")], [(1, "collect 1.00 s  learn 2.00 s"), (0, "")],
             [(4, "return 1.23"), (0, "")], [(3.5, "success 50% hit 50% fall 0% of 2 throws"),
                                             (6, "success 50% hit 50% fall 0%"), (0, "")],
             [(2, "style 0.50"), (0, "")], [(1.5, "ETA 1:00:00 (max_iterations)"), (0, "ETA 1:00:00")]]
    assert fit_line(parts, 200) == "  ".join(part[0][1] for part in parts)  # wide enough: everything
    assert fit_line(parts, 100) == ("iteration 12/20000  1,234 steps/s  return 1.23  success 50% hit 50% fall 0% of 2 "
                                    "throws  ETA 1:00:00")
    assert fit_line(parts, 80) == "iteration 12/20000  1,234 steps/s  success 50% hit 50% fall 0%  ETA 1:00:00"
    assert fit_line(parts, 40) == "iteration 12/20000  1,234 steps/s  ETA 1:00:00"  # what always stays


def test_a_stop_request_says_how_long_it_waits(capsys):
    from pacman_rl.rl.train import StopRequest

    stop = StopRequest(lambda: 3.2)
    stop._handle(signal.SIGINT, None)
    assert capsys.readouterr().out == "stopping after this iteration, about 3 s from now (Ctrl-C again abandons it)\n"
    with pytest.raises(KeyboardInterrupt):
        stop._handle(signal.SIGINT, None)


def test_a_physics_overflow_names_the_flag(tmp_path, capfd):
    """Too few constraint rows: one line naming ``--set sim.njmax=...``, instead of mjwarp's own
    per-world print ("increase njmax") at every step."""
    train("none_state.yaml", ["env.num_envs=2", "train.ppo.num_steps_per_env=2", "train.max_iterations=2",
                              "train.amp=false", "sim.njmax=40", *SMALL], run_dir=str(tmp_path / "run"))
    out = capfd.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("physics")]
    assert len(lines) == 1 and re.fullmatch(r"physics, iteration 1: [12] of 2 worlds needed more constraint rows than "
                                            r"sim\.njmax = 40 allocates \(the excess was left out of the solve\): "
                                            r"raise it, e\.g\. --set sim\.njmax=80", lines[0]), out
    assert "please increase" not in out


@pytest.mark.long
def test_ctrl_c_before_training_is_one_line_and_leaves_nothing(tmp_path):
    """A real SIGINT while the environment builds (before the training loop): one line on stderr,
    exit code 130, no traceback, no run directory."""
    run = tmp_path / "run"
    proc = subprocess.Popen([*TRAIN, "--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set",
                             "env.num_envs=8"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=QUIET_ENV, preexec_fn=_ctrl_c_as_from_a_terminal)
    header = proc.stdout.readline()
    assert header.startswith("pacman-train link_cbf_state.yaml: PPO on cpu"), header
    proc.send_signal(signal.SIGINT)  # the header is printed just before the environment is built
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, out + err
    assert err.strip().splitlines() == ["interrupted (Ctrl-C) before training began: nothing was written"], err
    assert "Traceback" not in out + err and not run.exists()


def test_ctrl_c_in_eval_and_play_is_one_line(exported, tmp_path, capsys, monkeypatch):
    """pacman-eval: one line, exit code 130, no --out folder; pacman-play: the targets ramp down
    and the summary line still comes, marked interrupted."""
    from pacman_rl.cli import eval_main, play_main
    from pacman_rl.deploy.loop import DeployLoop

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(DodgeEnv, "__init__", interrupted)
    with pytest.raises(SystemExit) as exit_:
        eval_main(["--policy", "statue", "--throws", "2", "--device", "cpu", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 130
    assert capsys.readouterr().err.splitlines() == ["interrupted (Ctrl-C): no result written"]
    assert not (tmp_path / "out").exists()
    step, calls = DeployLoop.step, [0]

    def step_then_interrupt(self):
        calls[0] += 1
        if calls[0] == 5:
            raise KeyboardInterrupt
        return step(self)

    monkeypatch.setattr(DeployLoop, "step", step_then_interrupt)
    with pytest.raises(SystemExit) as exit_:
        play_main(["--policy", str(exported / "state" / "export"), "--seconds", "5", "--no-realtime"])
    assert exit_.value.code == 130  # ramped down and summed up, but stopped by a Ctrl-C
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("interrupted (Ctrl-C): 4 steps, latency mean"), out


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_names_each_commands_own_flag(tmp_path, capsys):
    from pacman_rl.cli import eval_main, train_main

    line = _cli_error(capsys, eval_main, "--policy", "statue", "--throws", "1", "--device", "cuda", "--out",
                      str(tmp_path / "out"))
    assert line == ("error: device cuda asked for, but torch sees no CUDA device on this machine: use --device cpu, "
                    "or --device auto"), line
    line = _cli_error(capsys, train_main, "--config", "link_cbf_state.yaml", "--run-dir", str(tmp_path / "run"),
                      "--set", "device=cuda")
    assert line.endswith("sees no CUDA device on this machine: use --set device=cpu, or device=auto"), line
    assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()


def _script_error(capsys, monkeypatch, script: str, *argv) -> str:
    """``python scripts/<script> argv`` (run in this process, as ``__main__``) must fail: its one
    stderr line (exit code 2, no traceback)."""
    import runpy

    path = PROJECT_ROOT / "scripts" / script
    monkeypatch.setattr(sys, "argv", [str(path), *argv])
    monkeypatch.setattr(sys, "path", list(sys.path))  # the scripts put src/ in front
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(path), run_name="__main__")
    assert exit_.value.code == 2, (script, argv, exit_.value.code)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_the_scripts_fail_in_one_line_naming_their_own_flags(tmp_path, capsys, monkeypatch):
    """Bad input to ``scripts/*.py`` (no CUDA device, a bad flag value, a missing or foreign file)
    is one line naming the script's own flag or the file, as the console scripts do."""
    if not torch.cuda.is_available():
        for script in ("bench_sim.py", "bench_tracker.py"):
            line = _script_error(capsys, monkeypatch, script, "--device", "cuda")
            assert line == ("error: device cuda asked for, but torch sees no CUDA device on this machine: use "
                            "--device cpu, or --device auto"), (script, line)
    not_a_curve = tmp_path / "throws.csv"
    not_a_curve.write_text("seed,speed\n0,3.0\n")
    cases = [("bench_sim.py", ["--worlds", "0"], "error: argument --worlds: must be ≥ 1, got 0 (bench_sim.py --help"),
             ("bench_sim.py", ["--device", "cpu", "--config", "nope.yaml"], "error: config file not found: nope.yaml"),
             ("bench_sim.py", ["--device", "cpu", "--worlds", "2", "--set", "env.num_envz=2"],
              "error: --set env.num_envz=2: unknown key 'env.num_envz'"),
             ("bench_deploy.py", ["--steps", "0"], "error: argument --steps: must be ≥ 1, got 0"),
             ("bench_estimator.py", ["--throws", "-1"], "error: argument --throws: must be ≥ 1, got -1"),
             ("bench_tracker.py", ["--throws", "0"], "error: argument --throws: must be ≥ 1, got 0"),
             ("camera_coverage.py", ["--fovy", "200"], "error: argument --fovy: must be below 180 degrees, got 200"),
             ("camera_noise_ablation.py", ["--policy", "statue"],
              "error: --policy statue: a camera policy's export is needed (the noise is the camera's)"),
             ("show_depth.py", ["--steps", "0"], "error: argument --steps: must be ≥ 1, got 0"),
             ("plot_curves.py", [str(tmp_path / "curve.csv"), "--out", str(tmp_path / "c.png")],
              f"error: curve not found: {tmp_path / 'curve.csv'}"),
             ("plot_curves.py", [str(not_a_curve), "--out", str(tmp_path / "c.png")],
              f"error: {not_a_curve}: not a curve.csv of pacman-train (no column env_steps, wall_seconds"),
             ("compact_cell.py", [str(tmp_path / "nocell")],
              f"error: compact_cell: no exported policy (policy.pt + policy.json) at {tmp_path / 'nocell'}"),
             ("decimate_meshes.py", ["--source", str(tmp_path / "nosuch")],
              f"error: --source {tmp_path / 'nosuch'}: no such folder"),
             ("make_motions.py", ["--out", str(not_a_curve)], f"error: --out {not_a_curve}: a file, not a folder")]
    for script, argv, start in cases:
        line = _script_error(capsys, monkeypatch, script, *argv)
        assert line.startswith(start), (script, line)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["throws.csv"]


def test_eval_world_counts_must_be_positive(tmp_path, capsys):
    from pacman_rl.cli import eval_main

    for n in ("-1", "0"):
        line = _cli_error(capsys, eval_main, "--policy", "statue", "--throws", "2", "--num-envs", n, "--out",
                          str(tmp_path / "out"))
        assert line == f"error: argument --num-envs: must be ≥ 1, got {n} (pacman-eval --help lists the flags)"
    assert not (tmp_path / "out").exists()


def test_the_weaker_cases_are_one_line_errors_that_leave_nothing(exported, tmp_path, capsys):
    """A bad learning rate (before torch is imported), an export folder or a truncated resume.pt
    given to --resume, a resume.pt given to --policy, bad throw timings for pacman-play, SAC asked
    for with a teacher, a state student for a state teacher."""
    from pacman_rl.cli import eval_main, play_main, train_main

    run = tmp_path / "run"
    check = ("import sys\nfrom pacman_rl.cli import train_main\ntry:\n    train_main(sys.argv[1:])\n"
             "except SystemExit as e:\n    print(e.code, 'torch' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", check, "--config", "link_cbf_state.yaml", "--run-dir", str(run),
                           "--set", "train.ppo.learning_rate=-1"], capture_output=True, text=True, env=QUIET_ENV)
    assert proc.stdout.strip() == "2 False", proc.stdout + proc.stderr  # checked before torch, the env, anything
    assert proc.stderr.strip() == ("error: --set train.ppo.learning_rate=-1: train.ppo.learning_rate = -1.0 must be "
                                   "> 0")
    state = exported / "state"
    line = _cli_error(capsys, train_main, "--resume", str(state / "export"), "--run-dir", str(run))
    assert line == (f"error: {state / 'export'} is an exported policy (policy.pt + policy.json), not a training "
                    f"checkpoint: resume {state / 'latest.pt'}"), line
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (state / "resume.pt").read_bytes()
    (cut / "resume.pt").write_bytes(data[: len(data) // 3])
    line = _cli_error(capsys, train_main, "--resume", str(cut / "resume.pt"), "--run-dir", str(run))
    assert line.startswith(f"error: cannot read checkpoint {cut / 'resume.pt'} ({len(data) // 3:,} bytes): truncated "
                           "or not a checkpoint"), line
    line = _cli_error(capsys, eval_main, "--policy", str(state / "resume.pt"), "--throws", "1", "--device", "cpu")
    assert line == (f"error: {state / 'resume.pt'} is a training checkpoint, not an exported policy: pass its run's "
                    f"export folder ({state / 'export'})"), line
    for flag, value, rule in (("--throws", "-2", "must be ≥ 0, got -2"), ("--every", "0", "must be a finite number "
                              "> 0, got 0"), ("--every", "-1", "must be a finite number > 0, got -1")):
        line = _cli_error(capsys, play_main, "--policy", str(state / "export"), flag, value)
        assert line == f"error: argument {flag}: {rule} (pacman-play --help lists the flags)", line
    line = _cli_error(capsys, train_main, "--config", "link_cbf_fixedcam.yaml", "--run-dir", str(run), "--set",
                      f"train.distill.teacher={state}", "train.algorithm=sac")
    assert line.startswith("error: --set train.algorithm=sac: train.algorithm = sac does not apply with "
                           "train.distill.teacher"), line
    line = _cli_error(capsys, train_main, "--config", "link_cbf_state.yaml", "--run-dir", str(run), "--set",
                      f"train.distill.teacher={state}", "device=cpu", "env.num_envs=2")
    assert line.startswith(f"error: train.distill.teacher {state}: the student is a state-oracle cell too"), line
    assert not run.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["cut"]


def test_help_names_every_learner():
    from pacman_rl.__main__ import USAGE
    from pacman_rl.cli import train_parser

    text = " ".join(train_parser().format_help().split())
    assert all(w in text for w in ("PPO", "SAC", "DAgger")), text
    assert all(w in USAGE for w in ("PPO", "SAC", "DAgger"))


def test_the_grid_shows_what_was_asked_and_breaks_lines_at_missing_cells(tmp_path, monkeypatch):
    """Only the evaluated regimes are in the table; a barrier mode's line has a gap (NaN) at a
    perception without a policy instead of a line drawn through it."""
    import matplotlib.axes

    from pacman_rl.eval.grid import plot_success_vs_observability, results_markdown

    row = dict(regime="reset", barrier="link_cbf", successes=5, throws=10, falls=0, success_pct=50.0, ci_low=30.0,
               ci_high=70.0, fall_pct=0.0)
    rows = [dict(row, perception="state"), dict(row, perception="fixed_camera")]
    table = results_markdown(rows, 10, 0)
    assert "| reset | state |" in table and "| deployment |" not in table
    drawn = []
    errorbar = matplotlib.axes.Axes.errorbar
    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar",
                        lambda self, x, y, **kw: drawn.append(list(y)) or errorbar(self, x, y, **kw))
    plot_success_vs_observability(rows, tmp_path / "plot.png")
    assert len(drawn) == 1 and drawn[0][0] == 50.0 and math.isnan(drawn[0][1]) and drawn[0][2] == 50.0


def test_a_log_file_keeps_the_whole_console_line(monkeypatch):
    """Fitted to a terminal's width, but not where the output goes to a file or a pipe (a GPU job's
    train.log keeps the dodge rates)."""
    from pacman_rl.rl.console import terminal_width

    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.setattr("sys.stdout.isatty", lambda: False, raising=False)
    assert terminal_width() >= 1000
    monkeypatch.setenv("COLUMNS", "80")
    assert terminal_width() == 80
