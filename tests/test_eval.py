"""pacman-eval: determinism, the statue band, falls are not successes, bad policies fail in one line."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import ConstPolicy

from pacman_rl import cli
from pacman_rl.config import load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.eval.benchmark import evaluate
from pacman_rl.eval.trials import Result, wilson_interval
from pacman_rl.robot import g1


def test_wilson_interval_matches_the_closed_form():
    lo, hi = wilson_interval(4, 100)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (1.6, 9.8)  # SPEC's example line
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert Result("x", "reset", [True] * 96 + [False] * 4, [False] * 100).summary() == \
        "success 4/100 = 4.0% [1.6, 9.8] falls 0"


def test_statue_is_deterministic_and_in_the_floor_band(capsys):
    a = evaluate("statue", throws_n=20, seed=0, device="cpu")
    b = evaluate("statue", throws_n=20, seed=0, device="cpu")
    assert a.hits == b.hits and a.falls == b.falls
    assert 0 <= a.successes <= 3  # 0–15 % of 20
    print(a.summary())


class _Crouch(torch.nn.Module):
    """Always commands a deep squat: knees and hips bent far beyond the default stand."""

    def __init__(self, obs_dim: int):
        super().__init__()
        action = torch.zeros(29)
        for name, a in (("hip_pitch", -4.0), ("knee", 5.0), ("ankle_pitch", -2.0)):
            for side in ("left", "right"):
                action[g1.JOINT_NAMES.index(f"{side}_{name}_joint")] = a
        self.register_buffer("action", action)
        self.obs_dim = obs_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action.expand(obs.shape[0], 29) + 0.0 * obs[:, :1]


def _export(module, tmp_path, perception="state"):
    cfg = load_config("base.yaml", [f"env.perception={perception}"])
    layout = actor_layout(4, perception)
    dim = max(s.stop for s in layout.values())
    torch.jit.script(module).save(str(tmp_path / "policy.pt"))
    (tmp_path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return tmp_path / "policy.pt"


def test_a_deep_crouch_is_a_fall_not_a_success(tmp_path):
    path = _export(_Crouch(390), tmp_path)
    result = evaluate(str(path), throws_n=4, seed=1, device="cpu")
    assert sum(result.falls) + sum(result.hits) == 4 and sum(result.falls) >= 1
    assert result.successes == 0


def test_wrong_sized_policy_fails_in_one_line(tmp_path, capsys):
    path = _export(torch.nn.Sequential(torch.nn.Linear(100, 29)), tmp_path)
    with pytest.raises(SystemExit) as exit_:
        cli.eval_main(["--policy", str(path), "--throws", "2", "--device", "cpu"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "390" in err and err.startswith("error: policy")


class _Zero(torch.nn.Module):
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], 29) + 0.0 * obs[:, :1]


@pytest.mark.long
def test_grid_runs_end_to_end_on_dummy_checkpoints(tmp_path):
    """The grid's refusals, its files, and the same rows from two worker processes. Long (about 30 s
    beside another test): it runs the grid twice, the second time in two worker processes (forked
    from a fork server that imports torch and Warp once), each building its own environments."""
    from pacman_rl.eval.grid import run_grid

    for name in ("joint_cbf_state",):  # its grid entries: the cell, its +filter on the truth and on the estimate
        export = tmp_path / "runs" / name / "20260101-000000" / "export"
        export.mkdir(parents=True)
        cfg = load_config(f"{name}.yaml")
        layout = actor_layout(4, "state")
        torch.jit.script(_Zero()).save(str(export / "policy.pt"))
        (export / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, 390, 0)))
    with pytest.raises(FileNotFoundError, match="no walk policy export"):
        run_grid(tmp_path / "runs", tmp_path / "out", throws_n=3, seed=0, device="cpu")
    with pytest.raises(FileNotFoundError, match="--walk-policy .*nowhere"):
        run_grid(tmp_path / "runs", tmp_path / "out", throws_n=3, seed=0, device="cpu",
                 walk_policy=tmp_path / "nowhere")
    assert not (tmp_path / "out").exists()  # a grid that fails leaves no files
    rows = run_grid(tmp_path / "runs", tmp_path / "out", throws_n=3, seed=0, device="cpu", regimes=("reset",))
    assert [(r["barrier"], r["ball_source"]) for r in rows] == [("joint_cbf", "truth"), ("joint_cbf_filter", "truth"),
                                                                ("joint_cbf_filter", "estimator")]
    for name in ("results.csv", "results.md", "success_vs_observability.png", "throws.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| reset | state |" in md and "/ 96 (" in md
    # two worker processes: the same rows in the same order
    assert run_grid(tmp_path / "runs", tmp_path / "out2", throws_n=3, seed=0, device="cpu", regimes=("reset",),
                    jobs=2) == rows


def test_grid_table_names_the_deployment_walk_policy():
    from pacman_rl.eval.grid import results_markdown

    row = dict(regime="deployment", perception="state", row="state", barrier="link_cbf", policy="p", successes=9,
               throws=10, falls=0, success_pct=90.0, ci_low=60.0, ci_high=98.0, fall_pct=0.0, recovery_falls=3,
               handover="throw", walk_policy="results/walk_cpu/export/policy.pt", ball_source="truth")
    md = results_markdown([row], 12, 0)
    assert md.startswith("Success % over 12 seeded reset throws and 10 deployment throws (seed 0)")
    assert "| deployment | state | — / 96 | 90 [60, 98] / 93 (-3) |" in md
    assert "walk policy: results/walk_cpu/export/policy.pt" in md and "state/link_cbf: 3" in md


def test_goto_command_points_home():
    from pacman_rl.switch import goto_command

    cmd = goto_command(torch.tensor([[1.0, 0.0], [0.0, 0.0]]), torch.tensor([0.0, 1.0]),
                       torch.zeros(2, 2), torch.zeros(2))
    assert cmd[0, 0] < 0 and abs(cmd[0, 1]) < 1e-6  # 1 m ahead of home: walk back
    assert cmd[1, 2] < 0 and cmd[1, :2].abs().max() < 1e-6  # turned left of the station heading: turn right
    assert (cmd.abs() <= torch.tensor([0.5, 0.3, 0.8])).all()


def test_deployment_regime_accounts_for_every_throw(tmp_path):
    from pacman_rl.eval.deployment import run_deployment_regime
    from pacman_rl.eval.trials import PolicyAdapter

    (tmp_path / "dodge").mkdir()
    (tmp_path / "walk").mkdir()
    dodge = _export(_Zero(), tmp_path / "dodge")
    walk_cfg = load_config("walk.yaml")
    torch.jit.script(_Zero()).save(str(tmp_path / "walk" / "policy.pt"))
    (tmp_path / "walk" / "policy.json").write_text(
        json.dumps(policy_metadata(walk_cfg, actor_layout(4, "none"), 384, 0)))
    result = run_deployment_regime(PolicyAdapter(str(dodge)),
                                   PolicyAdapter(str(tmp_path / "walk" / "policy.pt"), "none"),
                                   worlds=2, rounds=2, device="cpu", walk_max_steps=25)
    assert result.n == 4 and result.regime == "deployment"
    assert "recovery_falls" in result.extra
    assert result.successes == 0  # a zero-action robot sags and falls within the trial window


def test_trace_plot_and_rerun_recording(tmp_path):
    result = evaluate("statue", throws_n=3, seed=2, device="cpu", out=str(tmp_path),
                      record=str(tmp_path / "rec.rrd"), record_throws=1)
    assert result.n == 3
    for name in ("barrier_trace.png", "rec.rrd", "result.json", "throws.json"):
        assert (tmp_path / name).stat().st_size > 0
    saved = json.loads((tmp_path / "result.json").read_text())
    assert saved["hits"] == result.hits and saved["summary"] == result.summary()
    assert saved["throws"] == 3 and saved["seed"] == json.loads((tmp_path / "throws.json").read_text())["seed"]


def test_a_deployment_sweep_records_the_throws_it_runs():
    """throws.json of the deployment regime: the (worlds, rounds) plan the regime flies, UP and DOWN
    alternating in every world, not the reset regime's sample."""
    from pacman_rl.eval.benchmark import throws_record
    from pacman_rl.eval.deployment import deployment_throws

    record = throws_record("deployment", 30, 4, rounds=6)
    assert (record["regime"], record["seed"], record["worlds"], record["rounds"]) == ("deployment", 4, 5, 6)
    assert record["up"] == [[True, False] * 3] * 5
    assert record["aim"] == deployment_throws(5, 6, 4).as_dict()["aim"]
    reset = throws_record("reset", 30, 4)
    assert reset["regime"] == "reset" and len(reset["up"]) == 30


def test_results_table_reports_falls_and_recovery_falls():
    from pacman_rl.eval.grid import results_markdown

    row = dict(regime="deployment", perception="gimbal", barrier="link_cbf", successes=90, throws=96, falls=2,
               success_pct=93.75, ci_low=87.0, ci_high=97.1, fall_pct=2.1, recovery_falls=3)
    md = results_markdown([row], 96, 0)
    assert "| deployment | gimbal | — / 92 | 94 [87, 97] / 94 (+0) |" in md
    assert "deployment gimbal/link_cbf: 2" in md and "gimbal/link_cbf: 3" in md.split("Recovery falls")[1]


def test_regime_both_needs_the_grid(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.eval_main(["--policy", "statue", "--regime", "both", "--throws", "2", "--device", "cpu"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --regime both needs --grid; evaluate one policy with --regime reset or deployment"



def test_throw_handover_walk_until_the_throw_then_the_dodge_policy_alone(tmp_path):
    """The paper's protocol: the walk policy acts on every step before each throw, the dodge policy
    on every step of its trial from the throw's own step on, with no blend, and the dodge policy's
    first observation of each throw holds the walk policy's last actions."""
    from pacman_rl.eval.deployment import SETTLE_DEPLOY_STEPS, run_deployment_regime
    from pacman_rl.eval.trials import PolicyAdapter

    for name in ("dodge", "walk"):
        (tmp_path / name).mkdir()
    _export(ConstPolicy(0.05), tmp_path / "dodge")
    torch.jit.script(ConstPolicy(-0.05)).save(str(tmp_path / "walk" / "policy.pt"))
    (tmp_path / "walk" / "policy.json").write_text(
        json.dumps(policy_metadata(load_config("walk.yaml"), actor_layout(4, "none"), 384, 0)))
    seen = []

    class _Recording(PolicyAdapter):  # the dodge policy, keeping every observation it is given
        def __call__(self, obs):
            seen.append(obs[0].clone())
            return super().__call__(obs)

    dodge = _Recording(str(tmp_path / "dodge" / "policy.pt"))
    log = []
    result = run_deployment_regime(dodge, PolicyAdapter(str(tmp_path / "walk" / "policy.pt"), "none"), worlds=1,
                                   rounds=2, device="cpu", walk_max_steps=25, log=log, handover="throw")
    assert result.n == 2 and result.extra["handover"] == "throw"
    live = [entry[0] for entry in log]
    weight = [entry[4] for entry in log]
    launches = [i for i in range(1, len(log)) if live[i] and not live[i - 1]]
    assert len(launches) == 2 and not live[0]
    assert weight[: launches[0]] == [0.0] * launches[0]  # from the start: the walk policy alone
    last_action = actor_layout(4, "state")["last_action"]
    for k in launches:
        assert weight[k - SETTLE_DEPLOY_STEPS : k] == [0.0] * SETTLE_DEPLOY_STEPS  # the walk policy's 1 s hold
        trial_end = k + live[k:].index(False) if False in live[k:] else len(log)
        assert weight[k:trial_end] == [1.0] * (trial_end - k)  # the dodge policy alone from the throw's step
        first = seen[k][last_action.start : last_action.stop]
        assert torch.allclose(first, torch.full_like(first, -0.05))  # 4 frames of the walk policy's actions


def test_camera_perturbations_parse_and_map_onto_the_trained_camera():
    from pacman_rl.eval.camera import parse_perturbations, perturbation_overrides

    assert parse_perturbations(["pitch=-3,0,3", "fovy=-5,5"]) == {"pitch": [-3.0, 0.0, 3.0], "fovy": [-5.0, 5.0]}
    with pytest.raises(ValueError, match="AXIS one of pitch, yaw, roll, fovy, x, y, z"):
        parse_perturbations(["tilt=3"])
    with pytest.raises(ValueError, match="must be numbers"):
        parse_perturbations(["pitch=a,b"])
    meta = {"depth": {"pitch": 20.0, "fovy": 54.0}}
    sets = dict(s.split("=", 1) for s in perturbation_overrides("pitch", 3.0, meta))
    assert float(sets["sim.camera_pitch"]) == 23.0 and float(sets["sim.camera_fovy"]) == 54.0
    sets = dict(s.split("=", 1) for s in perturbation_overrides("fovy", -5.0, meta))
    assert abs(float(sets["sim.camera_fovy"]) - 51.3) < 1e-9 and float(sets["sim.camera_pitch"]) == 20.0
    sets = dict(s.split("=", 1) for s in perturbation_overrides("z", 2.0, meta))
    assert sets["sim.camera_offset"] == "[0.0,0.0,0.02]"
    assert parse_perturbations(["occluders=visual"]) == {"occluders": ["visual"]}
    with pytest.raises(ValueError, match="among collision, visual"):
        parse_perturbations(["occluders=glass"])
    sets = dict(s.split("=", 1) for s in perturbation_overrides("occluders", "visual", meta))
    assert sets["env.camera.occluders"] == "visual" and float(sets["sim.camera_pitch"]) == 20.0
    with pytest.raises(SystemExit) as exit_:
        cli.eval_main(["--policy", "statue", "--camera-perturb", "pitch=3", "--throws", "2", "--device", "cpu"])
    assert exit_.value.code == 2


def test_the_grid_gives_camera_cells_clean_and_noisy_side_by_side(tmp_path, monkeypatch):
    """``--camera-noise both``: each camera cell twice (clean, and with the training's depth
    randomisation in the env), the state cells once; results.md holds the noisy row under the
    clean one."""
    from pacman_rl.eval import grid
    from pacman_rl.eval.trials import Result

    for name, perception in (("link_cbf_state", "state"), ("link_cbf_fixedcam", "fixed_camera")):
        export = tmp_path / "runs" / name / "export"
        export.mkdir(parents=True)
        layout = actor_layout(4, perception)
        torch.jit.script(_Zero()).save(str(export / "policy.pt"))
        (export / "policy.json").write_text(json.dumps(policy_metadata(load_config(f"{name}.yaml"), layout,
                                                                       max(s.stop for s in layout.values()), 0)))
    seen = []

    def fake_reset(policy, throws, device, num_envs, seed, on_step=None, overrides=()):
        seen.append((policy.perception, tuple(overrides)))
        k = len(seen)
        return Result(policy.spec, "reset", [i < k for i in range(len(throws))], [False] * len(throws),
                      up=[True, False] * (len(throws) // 2), starts=["reset"] * len(throws))

    monkeypatch.setattr(grid, "run_reset_regime", fake_reset)
    rows = grid.run_grid(tmp_path / "runs", tmp_path / "out", throws_n=4, seed=0, device="cpu", regimes=("reset",),
                         camera_noise="both")
    assert sorted(seen) == [("fixed_camera", ()), ("fixed_camera", ("env.camera.randomize=true",)), ("state", ())]
    assert {(r["row"], r["camera_noise"]) for r in rows} == {("state", "off"), ("fixed_camera", "off"),
                                                              ("fixed_camera_noisy", "train")}
    md = (tmp_path / "out" / "results.md").read_text().splitlines()
    at = [i for i, line in enumerate(md) if line.startswith("| reset | fixed_camera")]
    assert len(at) == 2 and md[at[1]].startswith("| reset | fixed_camera (noisy depth) |") and at[1] == at[0] + 1


def test_the_noise_ablation_turns_off_all_but_one_knob_at_a_time():
    """scripts/camera_noise_ablation.py: clean, all the noise, each knob alone (every other knob's
    fields at 0, its own untouched), all but the clutter; every field names a real config key."""
    import runpy

    from pacman_rl import PROJECT_ROOT

    script = runpy.run_path(str(PROJECT_ROOT / "scripts" / "camera_noise_ablation.py"))
    knobs, cases = script["KNOBS"], script["cases"]()
    assert [c[0] for c in cases[:2]] == ["clean", "all of the training's noise"] and cases[0][1] == "off"
    for name, fields in knobs.items():
        _, noise, sets = next(c for c in cases if c[0] == f"{name} alone")
        zeroed = {s.split("=")[0] for s in sets}
        assert noise == "train" and not zeroed & set(fields)
        assert zeroed == {f for k, fs in knobs.items() if k != name for f in fs}
        load_config("link_cbf_fixedcam.yaml", sets)  # every key exists
    assert cases[-1][2] == ["env.camera.clutter_fraction=0.0"]
    # --clutter: the other knobs off and the clutter in every world, each variant a real config
    other = {f for k, fs in knobs.items() if k != "clutter" for f in fs}
    for name, noise, sets in script["clutter_cases"]()[1:]:
        cfg = load_config("link_cbf_fixedcam.yaml", sets)
        assert noise == "train" and cfg.env.camera.clutter_fraction == 1.0, name
        assert all(getattr(cfg.env.camera, f.split(".")[-1]) == 0 for f in other), name
