"""The learners' rsl-rl-lib 6.1 configurations: one builder per learner, no branches elsewhere.

Owns turning a ``Config`` into the runner/algorithm/model dict rsl-rl expects (``LEARNERS``:
PPO, SAC, DAgger), what each learner needs of the environment (``env_options``), the SAC replay's
size and memory, and the learner settings sized for a CPU (``CPU_SIZES``: what ``pacman-train``
takes on a CPU where the user set nothing). A new learner is one builder here and, where rsl-rl
lacks it, one module of its own (``rl/amp.py``, ``rl/distill.py``). It builds no model and runs
nothing.
"""

from __future__ import annotations

from pacman_rl.config import Config
from pacman_rl.envs.observations import CRITIC_GROUPS


def _model(cfg: Config, dims, **extra) -> dict:
    t = cfg.train
    return {"class_name": "MLPModel", "hidden_dims": list(dims), "activation": t.activation, "obs_normalization": True,
            **extra}


def amp_config(cfg: Config, obs_dim: int, num_envs: int, num_steps: int) -> dict:
    """The ``amp_cfg`` argument of the AMP learners (``rl/amp.py``) for ``obs_dim`` features per
    state, ``num_envs`` worlds and iterations of ``num_steps`` control steps."""
    a = cfg.train.amp
    return {"obs_dim": obs_dim, "motion_dir": cfg.env.motion_dir or None, "task_share": a.task_share,
            "style_weight": cfg.env.rewards.amp_style, "hidden_dims": list(a.hidden_dims),
            "weight_decay": list(a.weight_decay), "learning_rate": a.learning_rate, "grad_penalty": a.grad_penalty,
            "max_grad_norm": a.max_grad_norm, "replay_size": a.replay_size,
            "pairs_per_iteration": max(1, round(a.pairs_per_step * num_envs * num_steps)), "num_batches": a.num_batches}


def _ppo(cfg: Config, env) -> dict:
    p = cfg.train.ppo
    algorithm = {"class_name": "pacman_rl.rl.amp:AMPPPO" if env.amp else "pacman_rl.rl.ppo:PacmanPPO",
                 "num_learning_epochs": p.num_learning_epochs, "num_mini_batches": p.num_mini_batches,
                 "clip_param": p.clip_param, "gamma": p.gamma, "lam": p.lam, "entropy_coef": p.entropy_coef,
                 "learning_rate": p.learning_rate, "max_grad_norm": p.max_grad_norm, "desired_kl": p.desired_kl,
                 "schedule": "adaptive", "critic_warmup": p.critic_warmup_iterations}
    if env.amp:
        algorithm["amp_cfg"] = amp_config(cfg, env.amp_obs_dim, env.num_envs, cfg.train.num_steps_per_env)
    return {"obs_groups": {"actor": ["actor"], "critic": list(CRITIC_GROUPS)},  # asymmetric actor-critic
            "algorithm": algorithm, "actor": _gaussian_actor(cfg, env),
            "critic": _model(cfg, cfg.train.critic_hidden_dims)}


def _gaussian_actor(cfg: Config, env) -> dict:
    """PPO's actor (and the DAgger student, which has its network): a Gaussian with the std floor,
    on an MLP or (``train.actor_network=conv``) the depth encoder of ``rl/models.py``."""
    p, t = cfg.train.ppo, cfg.train
    actor = _model(cfg, t.actor_hidden_dims, distribution_cfg={
        "class_name": "GaussianDistribution", "init_std": p.init_noise_std, "std_range": [p.min_action_std, 1e6]})
    if t.actor_network == "conv":
        from pacman_rl.contract import DEPTH_SLOT, FRAME_H, FRAME_W

        depth = env.layout[DEPTH_SLOT]
        actor.update(class_name="pacman_rl.rl.models:DepthConvModel", depth_start=depth.start, frames=depth.frames,
                     height=FRAME_H, width=FRAME_W, channels=list(t.conv_channels), latent=t.conv_latent)
    return actor


def replay_capacity(cfg: Config, num_envs: int) -> int:
    """Transitions the SAC replay holds in all."""
    return cfg.train.sac.replay_per_world * num_envs


def warmup_transitions(cfg: Config, num_envs: int) -> int:
    """Transitions SAC collects before its first update: ``num_warmup_transitions``, at most half
    the replay (a small replay still learns)."""
    return min(cfg.train.sac.num_warmup_transitions, replay_capacity(cfg, num_envs) // 2)


def _sac(cfg: Config, env) -> dict:
    s = cfg.train.sac
    cuda = str(env.device).startswith("cuda")
    reach = [s.action_bound * float(r) for r in env.action_reach]  # the squashed actions' span per joint
    network = {}
    if s.network == "residual":  # batch norm normalises the inputs (FlashSAC): no running normaliser
        network = {"network_cfg": {"class_name": "rsl_rl.modules.mlp:ResidualMLP", "hidden_dim": s.residual_width},
                   "obs_normalization": False}
    actor = _model(cfg, cfg.train.actor_hidden_dims, distribution_cfg={
        "class_name": "SquashedGaussianDistribution",
        "action_range": [[-r for r in reach], reach]}, **network)
    critic = dict(_model(cfg, cfg.train.critic_hidden_dims, **network), class_name="QMLPModel")
    algorithm = {
        "class_name": "pacman_rl.rl.amp:AMPSAC" if env.amp else "SAC",
        "num_updates": s.updates_per_step * s.num_steps_per_env, "batch_size": s.batch_size,
        "num_return_steps": s.num_return_steps, "gamma": s.gamma, "tau": s.tau,
        "actor_update_interval": s.actor_update_interval,
        "num_warmup_transitions": warmup_transitions(cfg, env.num_envs),
        "actor_learning_rate": s.actor_learning_rate, "critic_learning_rate": s.critic_learning_rate,
        "alpha_learning_rate": s.alpha_learning_rate, "max_grad_norm": s.max_grad_norm or None,
        "weight_decay": s.weight_decay, "init_alpha": s.init_alpha, "target_entropy_std": s.target_entropy_std,
        "critic_loss_type": s.critic_loss, "num_bins": s.num_bins, "value_range": list(s.value_range),
        "reward_normalization": s.reward_normalization, "reward_normalization_max_return": s.max_return,
        "exploration_type": s.exploration, "noise_repeat_exponent": s.noise_repeat_exponent,
        "max_noise_repeat_steps": s.max_noise_repeat_steps, "use_mixed_precision": s.mixed_precision and cuda,
        "use_cuda_graph": s.cuda_graph and cuda, "num_critics": s.num_critics,
        "replay_buffer_capacity": replay_capacity(cfg, env.num_envs),
    }
    if s.symmetry:
        algorithm["symmetry_cfg"] = {"data_augmentation_func": "pacman_rl.rl.symmetry:data_augmentation",
                                     "use_data_augmentation": True}
    if env.amp:
        algorithm["amp_cfg"] = amp_config(cfg, env.amp_obs_dim, env.num_envs, cfg.train.num_steps_per_env)
    return {"obs_groups": {"actor": ["actor"], "critic": list(CRITIC_GROUPS)},
            "algorithm": algorithm, "actor": actor, "critic": critic}


def _dagger(cfg: Config, env) -> dict:
    """The student has the actor's network and observation, the teacher is an export."""
    from pacman_rl.rl.distill import resolve_teacher

    d = cfg.train.distill
    return {"obs_groups": {"student": ["actor"], "teacher": ["teacher"]},
            "algorithm": {"class_name": "pacman_rl.rl.distill:DAgger", "learning_rate": d.learning_rate,
                          "max_grad_norm": d.max_grad_norm, "loss_type": "mse", "mix_iterations": d.mix_iterations,
                          "dataset_size": d.dataset_size, "batch_size": d.batch_size, "reuse": d.reuse,
                          "final_learning_rate": d.final_learning_rate, "decay_iterations": d.decay_iterations},
            "student": _gaussian_actor(cfg, env),
            "teacher": {"class_name": "pacman_rl.rl.distill:TeacherPolicy", "path": str(resolve_teacher(d.teacher))}}


LEARNERS = {"ppo": _ppo, "sac": _sac, "dagger": _dagger}
"""``TrainCfg.learner`` → the builder of its rsl-rl runner configuration."""


def rsl_rl_config(cfg: Config, env) -> dict:
    """The runner/algorithm/model dict rsl-rl-lib 6.1 expects, for the learner ``cfg`` selects."""
    return {"num_steps_per_env": cfg.train.num_steps_per_env, "save_interval": cfg.train.save_interval,
            "logger": "tensorboard", "check_for_nan": True, **LEARNERS[cfg.train.learner](cfg, env)}


def env_options(cfg: Config) -> dict:
    """What the learner needs of the environment: AMP features, terminal observations (SAC)."""
    return {"amp_features": cfg.train.amp.enabled and cfg.train.learner != "dagger",
            "final_obs": cfg.train.learner == "sac"}


CPU_SIZES = {"sac": {"train.sac.batch_size": 512, "train.sac.updates_per_step": 2}}
"""Per learner, the settings ``pacman-train`` takes on a CPU where the user set none of them (the
defaults are sized for 8192 GPU worlds). SAC's 4096-transition batches × 8 updates per step took
16 s of learning per 4-step iteration at 64 CPU worlds (15 env steps/s); 512 × 2 gave 350 env
steps/s on the same 2-core machine (README "Learners")."""


def cpu_sized(cfg: Config, chosen_keys: set[str]) -> list[str]:
    """``key=value`` overrides that size ``cfg``'s learner for a CPU, unless the user chose any of
    those keys (then none: the user's sizing stands)."""
    sizes = CPU_SIZES.get(cfg.train.learner, {})
    if not sizes or chosen_keys & set(sizes):
        return []
    return [f"{k}={v}" for k, v in sizes.items()]


def cpu_sizing_hint(cfg: Config) -> str | None:
    """A suggestion when the learner's settings on a CPU are larger than ``CPU_SIZES``."""
    sizes = CPU_SIZES.get(cfg.train.learner, {})
    current = {k: _lookup(cfg, k) for k in sizes}
    if not sizes or all(current[k] <= v for k, v in sizes.items()):
        return None
    return (f"{cfg.train.learner.upper()} on the CPU with GPU-sized settings ("
            + ", ".join(f"{k}={current[k]}" for k in sizes) + "): iterations will be slow; CPU-sized: --set "
            + " ".join(f"{k}={v}" for k, v in sizes.items()))


def _lookup(cfg: Config, dotted: str):
    node = cfg
    for part in dotted.split("."):
        node = getattr(node, part)
    return node


def replay_note(cfg: Config, env) -> str | None:
    """The SAC replay's size and memory, as allocated at the first step, and its batch's share."""
    if cfg.train.learner != "sac":
        return None
    obs = env.get_observations()
    floats = 2 * sum(obs[g].shape[-1] for g in CRITIC_GROUPS) + env.num_actions + 1  # s and s', a, r
    if env.amp:
        floats += 1 + 2 * env.amp_obs_dim  # task part, (s, s') features
    capacity = replay_capacity(cfg, env.num_envs)
    gb = capacity * (4 * floats + 2) / 1e9  # + done and terminated flags
    note = (f"SAC replay: {cfg.train.sac.replay_per_world} transitions per world, {capacity:,} in all, "
            f"{gb:.2f} GB on {env.device}")
    batch = cfg.train.sac.batch_size
    if batch * 4 > capacity:
        note += (f"; a batch of {batch:,} is {100 * batch / capacity:.0f}% of it (raise train.sac.replay_per_world "
                 "or lower train.sac.batch_size)")
    return note
