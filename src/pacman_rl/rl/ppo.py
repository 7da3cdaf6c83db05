"""PPO for the dodge cells: rsl-rl's PPO that learns only from the steps its own policy acted.

In hand-over worlds (``env.handover``) a frozen walk policy acts between throws, and the
environment flags each world's step in ``extras["policy_acted"]``. The transitions of the walk
policy's steps stay in the rollout: the critic learns their values, and the returns of the steps
that follow bootstrap through them. But the action sampled there was never executed, so it gets no
credit: after the returns are computed, the advantages are normalised over the policy's own steps
and set to zero on the others, which leaves them out of the surrogate loss. (Their expected
gradient would be zero anyway, since the outcome did not depend on the sampled action; dropping
them removes their variance.) Without the flag this is rsl-rl's PPO unchanged.

A critic warm-up (``critic_warmup`` updates, ``train.ppo.critic_warmup_iterations``): the first
updates of a run train the critic alone (advantages and entropy bonus zeroed, the step size fixed
at its start value): a warm-started actor (``train.init_actor``) is then not steered by a critic
that knows nothing yet.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict


class PacmanPPO(PPO):
    """rsl-rl's PPO with the advantages of other policies' steps zeroed (see the module docstring)."""

    def __init__(self, *args, critic_warmup: int = 0, **kwargs):
        super().__init__(*args, **kwargs)
        self.acted: torch.Tensor | None = None
        """(T, N, 1) the policy's own action was executed at rollout step t (None: always)."""
        self.critic_warmup = critic_warmup
        """Updates left in which only the critic learns (see the module docstring)."""

    def update(self) -> dict:
        if self.critic_warmup <= 0:
            return super().update()
        self.critic_warmup -= 1
        saved = self.entropy_coef, self.schedule, self.learning_rate
        self.storage.advantages = torch.zeros_like(self.storage.advantages)  # no policy gradient: a zero surrogate
        self.entropy_coef, self.schedule = 0.0, "fixed"
        try:
            return super().update()
        finally:
            self.entropy_coef, self.schedule, self.learning_rate = saved

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor,
                         extras: dict) -> dict:
        flag = extras.get("policy_acted")
        if flag is not None:
            if self.acted is None:
                st = self.storage
                self.acted = torch.ones(st.num_transitions_per_env, st.num_envs, 1, dtype=torch.bool,
                                        device=self.device)
            self.acted[self.storage.step] = flag.view(-1, 1).to(self.device)
        return super().process_env_step(obs, rewards, dones, extras)

    def compute_returns(self, obs: TensorDict) -> None:
        super().compute_returns(obs)
        if self.acted is None:
            return
        if self.normalize_advantage_per_mini_batch:  # rsl-rl would renormalise the zeroed steps per minibatch
            raise ValueError("hand-over worlds (extras['policy_acted']) need advantages normalised over the "
                             "rollout: leave PPO's per-minibatch advantage normalisation off")
        st, mask = self.storage, self.acted.float()
        adv = st.returns - st.values
        n = mask.sum().clamp(min=2.0)
        mean = (adv * mask).sum() / n
        std = (((adv - mean) * mask).square().sum() / (n - 1)).sqrt()
        st.advantages = (adv - mean) / (std + 1e-8) * mask
