"""``PacmanRunner``: one training loop for every learner (PPO, SAC, DAgger) on DodgeEnv / WalkEnv.

Owns the loop on rsl-rl-lib 6.1's ``OnPolicyRunner`` (collection, update, logging), the learner's
phases as the user sees them (SAC's warm-up, announced when it starts and when it ends, and the
refill of the replay after a resume), a wall-clock budget, stop requests, checkpoints every
``save_interval`` iterations, at the end and of the last finished iteration when a second Ctrl-C
abandons one (``rl/checkpoint.py`` writes them, a policy export beside each), resuming (counters,
learning rate and optimisers where saved, weights of other shapes refused in one line), step and
time counters that survive a resume, the physics overflow notes, and gloo on the CPU under
``torchrun`` (rank 0 alone writes and prints). The console is ``rl/console.py``'s; the learners'
configurations are ``rl/learners.py``'s.

Iterations are counted one way everywhere a user sees them: "iteration n" is the n-th completed
iteration (1-based), ``model_<n>.pt`` is saved after it, ``curve.csv`` and ``policy.json`` carry n.
"""

from __future__ import annotations

import copy
import math
import os
import statistics
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils import find_nonfinite, raise_if_nonfinite

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import Config, config_to_dict
from pacman_rl.contract import export_policy, policy_metadata
from pacman_rl.rl import checkpoint as ckpt
from pacman_rl.rl.console import (
    CURVE_RATES,
    IterationClock,
    Progress,
    append_curve_row,
    iteration_line,
    learning_curve_values,
    quiet_stdout,
)


class BudgetSpent(Exception):
    """Raised after an iteration's logging once ``train.max_minutes`` has passed (or, with an
    argument, once a stop was requested): training saves and ends."""


class PacmanRunner(OnPolicyRunner):
    """rsl-rl's runner for any learner, with its own loop (see the module docstring)."""

    progress_every_s = 10.0
    """Seconds between progress lines while one phase of an iteration lasts (long CPU
    iterations; a GPU iteration is over long before the first)."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str, cfg: Config,
                 started: float | None = None, verbose: bool = False):
        """``started``: ``time.monotonic()`` at which ``train.max_minutes`` began (default: now)."""
        self.pacman_cfg = cfg
        self.verbose = verbose
        self.stop_request = None
        """Set by ``train``: a ``StopRequest`` whose signal ends training after an iteration."""
        self.started = time.monotonic() if started is None else started
        budget_s = 60.0 * cfg.train.max_minutes
        self.deadline = self.started + budget_s if budget_s > 0 else None
        self.wall_before = 0.0
        """Wall-clock seconds of earlier invocations of this run (restored on resume)."""
        self.clock = IterationClock()
        self.iteration_started: float | None = None
        self.saved_once = False
        self.saved_at: int | None = None
        self.finished: dict | None = None  # a copy of the last finished iteration's state no checkpoint holds
        self.under_way: int | None = None  # the iteration being run (1-based; None between iterations)
        self.compile_note = ""  # the first collection step's progress note (``train.BUILD_NOTE``)
        self.warmed_up = False
        """A warm-up iteration ran and the first update since has not been announced yet."""
        self.warned_overflow: set[str] = set()
        with quiet_stdout(verbose):  # rsl-rl prints its model summaries
            super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        # the git state of this project (not of the installed rsl-rl) goes with each run
        self.logger.git_status_repos = [str(PROJECT_ROOT)] if (PROJECT_ROOT / ".git").exists() else []
        self.current_learning_iteration = -1  # the index of the last completed iteration
        self.rank = int(os.getenv("RANK", "0"))

    @property
    def iterations_done(self) -> int:
        return self.current_learning_iteration + 1

    def say(self, line: str) -> None:
        """Print ``line`` on rank 0 only."""
        if self.rank == 0:
            print(line, flush=True)

    def _configure_multi_gpu(self) -> None:
        world = int(os.getenv("WORLD_SIZE", "1"))
        if world > 1 and not str(self.device).startswith("cuda"):
            self.gpu_world_size, self.is_distributed = world, True
            self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
            self.gpu_global_rank = int(os.getenv("RANK", "0"))
            self.cfg["multi_gpu"] = {"global_rank": self.gpu_global_rank, "local_rank": self.gpu_local_rank,
                                     "world_size": world}
            if not torch.distributed.is_initialized():
                torch.distributed.init_process_group(backend="gloo", rank=self.gpu_global_rank, world_size=world)
            return
        super()._configure_multi_gpu()

    @property
    def wall_seconds(self) -> float:
        """Wall-clock seconds of this run so far, earlier invocations included."""
        return self.wall_before + time.monotonic() - self.started

    # ------------------------------------------------------------------ phases

    def warmup_left(self) -> int:
        """Iterations from now whose update does not run yet (SAC waits until its replay holds
        ``num_warmup_transitions``); 0 for the other learners."""
        need = getattr(self.alg, "num_warmup_transitions", None)
        storage = getattr(self.alg, "storage", None)
        if need is None or not hasattr(storage, "size"):
            return 0
        per_iteration = self.cfg["num_steps_per_env"] * self.env.num_envs
        return max(0, math.ceil((need - storage.size) / per_iteration) - 1)

    def _announce_warmup(self) -> None:
        left = self.warmup_left()
        if not left:
            return
        first, need = self.iterations_done + 1, self.alg.num_warmup_transitions
        span = f"iteration {first}" if left == 1 else f"iterations {first}–{first + left - 1}"
        if getattr(self.alg, "_actor_loaded", False):
            self.say(f"SAC: the replay is not saved with a checkpoint; it refills to {need:,} transitions in {span} "
                     "(the resumed actor acts, no updates), then learning goes on")
        else:
            self.say(f"SAC warm-up: random actions and no updates until the replay holds {need:,} transitions "
                     f"({span}); the ETA counts the learning iterations once one has run")

    def seconds_left_in_iteration(self) -> float | None:
        """About how long the running iteration still takes (its phase's recent median)."""
        if self.iteration_started is None:
            return None
        typical = self.clock.typical("warm-up" if self.warmup_left() else "learning")
        return None if typical is None else max(0.0, typical - (time.monotonic() - self.iteration_started))

    # ------------------------------------------------------------------ the loop

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """Run ``num_learning_iterations`` iterations (fewer if the budget or a stop request ends
        them), saving every ``save_interval`` and at the end."""
        if init_at_random_ep_len:
            self.env.episode_length_buf = torch.randint_like(self.env.episode_length_buf,
                                                             high=int(self.env.max_episode_length))
        self.target = self.iterations_done + num_learning_iterations
        obs = self.env.get_observations().to(self.device)
        self.alg.train_mode()
        if self.is_distributed:
            self.alg.broadcast_parameters()
        with quiet_stdout(self.verbose):
            self.logger.init_logging_writer()
        self._announce_warmup()
        steps = self.cfg["num_steps_per_env"]
        try:
            with Progress(self.progress_every_s if self.rank == 0 else math.inf) as progress:
                for it in range(self.iterations_done, self.target):
                    start, self.iteration_started, self.under_way = time.time(), time.monotonic(), it + 1
                    warming = self.warmup_left() > 0
                    with torch.inference_mode():
                        nonfinite: dict[str, torch.Tensor] = {}
                        for k in range(steps):
                            progress.set(f"iteration {it + 1}/{self.target}: collecting, step {k + 1}/{steps}",
                                         "" if k else self.compile_note)
                            actions = self.alg.act(obs)
                            obs, rewards, dones, extras = self.env.step(actions.to(self.env.device))
                            for source, flag in find_nonfinite(obs, rewards, dones, extras).items():
                                nonfinite[source] = nonfinite[source] | flag if source in nonfinite else flag
                            obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                            self.logger.process_env_step(dones, extras, self.alg.process_env_step(obs, rewards, dones,
                                                                                                  extras))
                        raise_if_nonfinite(nonfinite)
                        self.compile_note = ""
                        collect_time = time.time() - start
                        start = time.time()
                        self.alg.compute_returns(obs)
                    progress.set(f"iteration {it + 1}/{self.target}: learning")
                    loss_dict, stats_dict = self.alg.update()
                    progress.set(None)
                    learn_time = time.time() - start
                    self.current_learning_iteration = it
                    phase = "warm-up" if warming else "learning"
                    self.clock.add(phase, collect_time + learn_time)
                    self.warmed_up |= warming
                    if self.warmed_up and not warming and loss_dict:  # before the line of its iteration
                        self.warmed_up = False
                        self.say(f"SAC warm-up done: updates began in iteration {self.iterations_done} "
                                 f"({self.alg.num_updates} gradient steps of {self.alg.batch_size:,} transitions "
                                 "per iteration)")
                    self._log(collect_time, learn_time, loss_dict, stats_dict, phase)
                    self._note_overflow()
                    if self.logger.writer is not None and self.iterations_done % self.cfg["save_interval"] == 0:
                        self.checkpoint()
                    elif self.logger.writer is not None:  # cloned: the next iteration changes it in place
                        self.finished = copy.deepcopy(self._state())
                    self.iteration_started = self.under_way = None
                    self._check_stop()
            if self.logger.writer is not None:
                self.checkpoint()
        except BudgetSpent as stop:
            if self.logger.writer is not None:
                self.checkpoint()
            if not stop.args:
                self.say(f"train.max_minutes={self.pacman_cfg.train.max_minutes:g} reached after iteration "
                         f"{self.iterations_done}")
        except KeyboardInterrupt:  # a second Ctrl-C abandons the iteration under way: the last finished one stays
            if self.finished is not None and self.logger.writer is not None:
                self.checkpoint(self.finished)
            raise
        finally:
            if getattr(self.alg, "release_cuda_graphs", None) is not None and self.is_distributed:
                self.alg.release_cuda_graphs()

    def _check_stop(self) -> None:
        if self.stop_request is not None and self.stop_request.signal is not None:
            raise BudgetSpent("interrupted")
        if self.deadline is not None:
            spent = torch.tensor([float(time.monotonic() >= self.deadline)], device=self.device)
            if self.is_distributed:  # every rank stops at the same iteration
                torch.distributed.all_reduce(spent, op=torch.distributed.ReduceOp.MAX)
            if spent.item():
                raise BudgetSpent

    def _note_overflow(self) -> None:
        """One line (once per kind and invocation) when the physics ran out of the contacts or
        constraint rows it allocates, naming the flag that raises them."""
        report = getattr(getattr(self.env, "sim", None), "overflow_report", None)
        if report is None:
            return
        for kind, line in report().items():
            if kind not in self.warned_overflow:
                self.warned_overflow.add(kind)
                self.say(f"physics, iteration {self.iterations_done}: {line}")

    def _log(self, collect_time: float, learn_time: float, loss_dict: dict, stats_dict: dict,
             phase: str = "learning") -> None:
        """tensorboard (rsl-rl's logger; its console block only with ``--verbose``), our console
        line and the ``curve.csv`` row of the iteration just completed."""
        logger = self.logger
        curve = learning_curve_values(logger.ep_extras)
        if logger.ep_extras:
            logger.ep_extras[0].update(curve)
        it = self.current_learning_iteration
        with quiet_stdout(self.verbose):
            logger.log(it=it, start_it=0, total_it=self.target, collect_time=collect_time, learn_time=learn_time,
                       loss_dict=loss_dict, stats_dict=stats_dict)
        if logger.writer is None:
            return
        rewards = logger.step_buffers.get("Training/mean_reward")
        row = {"iteration": self.iterations_done, "env_steps": logger.tot_timesteps,
               "train_seconds": round(logger.tot_time, 3), "wall_seconds": round(self.wall_seconds, 3),
               "throws_resolved": curve.get("dodge/throws_resolved", 0),
               **{k.split("/")[1]: curve.get(k, math.nan) for k in CURVE_RATES},
               "mean_reward": statistics.mean(rewards) if rewards else math.nan,
               "mean_episode_length": statistics.mean(logger.length_buffer) if logger.length_buffer else math.nan,
               "style_share": stats_dict.get("amp/style_share", math.nan),
               "behavior_loss": loss_dict.get("behavior", ""),
               "collect_seconds": round(collect_time, 4), "learn_seconds": round(learn_time, 4)}
        append_curve_row(Path(logger.log_dir) / "curve.csv", row)
        self.say(self.console_line(row, collect_time + learn_time, phase, stats_dict))

    def console_line(self, row: dict, iteration_s: float, phase: str = "learning", stats: dict | None = None,
                     width: int | None = None) -> str:
        """The console line of the iteration of ``row`` (``console.iteration_line``)."""
        steps = self.cfg["num_steps_per_env"] * self.env.num_envs * self.gpu_world_size
        return iteration_line(row, iteration_s, steps, self.target, self.clock, self.warmup_left(), self.deadline,
                              phase, stats, width)

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self, state: dict | None = None) -> Path:
        """``model_<n>.pt`` (the full checkpoint after n iterations; of ``state``, an earlier one's,
        where given), ``latest.pt``, ``resume.pt`` and the exports; then only the newest
        ``train.keep_checkpoints`` stay. A stop request's second signal waits until they are written."""
        done = self.iterations_done if state is None else state["iter"] + 1
        path = Path(self.logger.log_dir) / f"model_{done}.pt"
        if self.saved_at == done:  # the last iteration's save (every save_interval) stands
            return path
        self.saved_at = done
        stop = self.stop_request
        if stop is not None:
            stop.saving = True
        try:
            if state is not None:  # the run ends here: its policy takes that iteration's weights back (the export)
                self.alg.get_policy().load_state_dict(next(state[k] for k in ckpt.ACTING_NETWORKS if k in state))
            self._write(state or self._state(), path)
            ckpt.prune_checkpoints(path.parent, self.pacman_cfg.train.keep_checkpoints, path)
        finally:
            if stop is not None:
                stop.saving = False
        if not self.saved_once:
            self.saved_once = True
            keep = self.pacman_cfg.train.keep_checkpoints
            kept = f"the newest {keep} model_<n>.pt" if keep else "every model_<n>.pt"
            one, rest = ckpt.checkpoint_bytes(path)
            total = f"about {(keep * one + rest) / 1e6:.0f} MB" if keep else f"{one / 1e6:.0f} MB more at every save"
            self.say(f"saved {path.name} ({path.stat().st_size / 1e6:.1f} MB); the run keeps {kept} "
                     f"(train.keep_checkpoints), latest.pt and resume.pt: {total}")
        return path

    def save(self, path: str, infos: dict | None = None) -> None:
        self._write(self._state(infos), Path(path))

    def _state(self, infos: dict | None = None) -> dict:
        """What a checkpoint holds now (the learner's own tensors, not copies)."""
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["infos"] = infos
        saved["pacman_config"] = config_to_dict(self.pacman_cfg)
        saved["counters"] = {"env_steps": self.logger.tot_timesteps, "train_seconds": self.logger.tot_time,
                             "wall_seconds": self.wall_seconds}
        saved["learning_rate"] = float(self.alg.learning_rate)
        return saved

    def _write(self, saved: dict, path: Path) -> None:
        """The checkpoint files of ``saved`` at ``path`` and the exports of the learner's policy."""
        meta = policy_metadata(self.pacman_cfg, self.env.layout, self.env.num_actor_obs, saved["iter"] + 1)
        actor = self.alg.get_policy()
        export_policy(actor, path.parent / "export" / path.stem, meta)
        latest = export_policy(actor, path.parent / "export", meta)  # the latest checkpoint's export, kept current
        ckpt.write_checkpoint(saved, path, latest.state_dict())  # resume.pt takes the policy's weights from it

    def _check_shapes(self, path, loaded: dict) -> None:
        """One line when a checkpoint's weights have other shapes than this config's (naming the
        group, the tensor and both shapes)."""
        for group, state in self.alg.save().items():
            if not group.endswith("_state_dict") or group.endswith("optimizer_state_dict") or group not in loaded:
                continue
            for name, mine in state.items():
                theirs = loaded[group].get(name)
                if torch.is_tensor(mine) and torch.is_tensor(theirs) and theirs.shape != mine.shape:
                    raise ValueError(f"checkpoint {path} does not fit this config: {group.removesuffix('_state_dict')} "
                                     f"{name} has shape {tuple(theirs.shape)} in the checkpoint, "
                                     f"{tuple(mine.shape)} here")

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None,
             loaded: dict | None = None):
        """A full checkpoint or a compact ``resume.pt`` (then without optimiser state: the
        optimisers start afresh at the saved learning rate); ``loaded``: its contents, already
        read (``checkpoint.read_checkpoint``)."""
        if loaded is None:
            loaded = ckpt.read_checkpoint(path, map_location=map_location)
        if loaded.get("compact") and load_cfg is None:
            load_cfg = {k.removesuffix("_state_dict"): True for k in loaded if k.endswith("_state_dict")}
            load_cfg.update(iteration=True, optimizer=False)
        ckpt.check_same_cell(path, loaded, self.pacman_cfg)
        self._check_shapes(path, loaded)
        try:
            resumed = self.alg.load(loaded, load_cfg, strict)
        except (RuntimeError, KeyError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(f"checkpoint {path} does not fit this config: {first}") from None
        if resumed:
            self.current_learning_iteration = loaded["iter"]
        if "learning_rate" in loaded and hasattr(self.alg, "optimizer"):
            self.alg.learning_rate = loaded["learning_rate"]
            for group in self.alg.optimizer.param_groups:
                group["lr"] = loaded["learning_rate"]
        counters = loaded.get("counters", {})
        self.logger.tot_timesteps = int(counters.get("env_steps", 0))
        self.logger.tot_time = float(counters.get("train_seconds", 0.0))
        self.wall_before = float(counters.get("wall_seconds", 0.0))
        return loaded["infos"]
