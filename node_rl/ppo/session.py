"""``TrainingSession``: everything one training process holds (the loop over it is ``loop.py``).

The networks and optimizer, the environments, the normalization and episode statistics,
the rollout buffer and collector, the TensorBoard log, the W&B run and the clocks. ``prepared``
builds it complete, in memory; ``open`` starts its writing into the run folder. ``state_dict`` and
``load_state_dict`` are the checkpoint: the two sit side by side so that whatever is saved is also
restored. The loop reads what the session exposes (``learning_rate``, ``collect_rollout``,
``finish_update``) and every change of its status goes through ``end``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Optional

import numpy as np
import torch

from .agent import build_agent, make_optimizer
from .checkpoint import restore_rng_state, rng_state, save_checkpoint
from .checks import checkpoint_must_fit
from .compiled import start_afresh
from .config import PPOConfig
from .envs import make_vector_env
from .episodes import EpisodeTracker
from .normalization import ObservationNormalizer, RewardScaler
from .provenance import PROVENANCE_FILE
from .rollout import NonFiniteData, RolloutBuffer, RolloutCollector
from .run_folder import RunFolder
from .outcomes import RunStatus, TrainingStopped
from .tracking import Tracker
from .update import loss_function


class TrainingCallback:
    """Hooks into training (SB3's callbacks, smaller): ``train(config, callback=...)`` calls them. Subclass it
    and override what you need; ``node_rl.bench.ppo_breakdown`` times the session's parts this way."""

    def on_training_start(self, session: "TrainingSession") -> None:
        """Once the session is open, just before its first update."""

    def on_update(self, session: "TrainingSession") -> None:
        """After each update (``session.iteration`` counts them), before its checkpoint, if one is due."""


class TrainingSession:
    @classmethod
    def prepared(cls, config: PPOConfig, device: torch.device, folder: RunFolder, observation_space, action_space,
                 state: Optional[dict] = None) -> "TrainingSession":
        """The session complete, in memory: built, at a new run's first observations or at the checkpoint
        ``state``, with its W&B run started (``--track``: a project it cannot log to refuses the run). Nothing
        is written into the folder until ``open``."""
        session = cls(config, device, folder, observation_space, action_space)
        try:
            try:
                if state is None:
                    session.start()
                else:
                    session.load_state_dict(state)
            except NonFiniteData as error:  # the very first observation: nothing can be trained (``open`` says so)
                session.unstartable = error
            session.tracker = Tracker.start(config, folder.path)  # before the log opens, which W&B mirrors
        except BaseException:
            session.close()
            raise
        return session

    def __init__(self, config: PPOConfig, device: torch.device, folder: RunFolder, observation_space, action_space):
        self.config, self.device, self.folder = config, device, folder
        torch.manual_seed(config.seed)
        self.agent = build_agent(config, observation_space, action_space).to(device)
        self.optimizer = make_optimizer(self.agent, config.learning_rate)
        self.envs = make_vector_env(config.env_id, config.num_envs, config.vector, config.max_episode_steps)
        obs_size = self.envs.single_observation_space.shape[0]
        self.normalize_obs = ObservationNormalizer(obs_size, config.normalize_observation, config.observation_clip)
        self.scale_reward = RewardScaler(config.num_envs, config.gamma, config.normalize_reward, config.reward_clip)
        self.episodes = EpisodeTracker(config.num_envs)
        self.buffer = RolloutBuffer(config.num_steps, config.num_envs, obs_size, device)
        if config.compile:
            start_afresh()
        self.loss_of = loss_function(config.compile)
        self.collector = RolloutCollector(self.envs, self.agent, self.normalize_obs, self.scale_reward,
                                          self.episodes, config.gamma, device, on_episode=self._log_episode,
                                          env_name=config.env_id, compile=config.compile)
        self.writer = None
        self.tracker = Tracker()  # --track's W&B run (``prepared`` starts it): it gets every scalar the writer gets
        self.unstartable: Optional[Exception] = None  # why the first observations cannot be trained on
        self.iteration = 0  # updates completed
        self.global_step = 0
        self.elapsed_before = 0.0  # training seconds of earlier sessions of this run
        self.ode_nfe = float("nan")
        self.status = RunStatus.RUNNING
        self.stop_reason: Optional[str] = None  # why a diverged or failed run stopped (summary.json's "reason")
        self.resumes: list[int] = []  # the step each later session of this run resumed from (summary.json)
        # the steps from which a segment ran on another machine or versions than the one before (provenance.json)
        self.ran_elsewhere: list[int] = []
        self.checkpointed_iteration: Optional[int] = None

    # -- starting --------------------------------------------------------------------------

    # ``start`` and ``load_state_dict`` work in memory only; ``open`` is the session's first write into the
    # folder, once nothing can refuse the run any more (trainer.py).

    def start(self) -> None:
        """A new run's first observations."""
        raw_obs, _ = self.envs.reset(seed=self.config.seed)
        self.collector.start(raw_obs)

    def state_dict(self) -> dict:
        # checkpoint_fields.py holds each field's rule, checked on reading: a field added or changed here needs
        # its rule there, or every reader refuses the checkpoints this writes.
        return {
            "config": dataclasses.asdict(self.config),  # what trained it: config.json is checked against it
            "iteration": self.iteration, "global_step": self.global_step, "elapsed_s": self.elapsed(),
            "model": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
            "obs_normalizer": self.normalize_obs.state_dict(), "reward_scaler": self.scale_reward.state_dict(),
            "episodes": self.episodes.state_dict(), "rng": rng_state(self.device),
            "env_replay": list(self.envs.call("replay_state")), "raw_obs": np.array(self.collector.raw_obs),
            "obs": self.collector.obs.cpu(), "resumes": list(self.resumes),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continues from a checkpoint: the environments are replayed to their saved state."""
        with checkpoint_must_fit(self.folder.checkpoint):
            self.agent.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        self.normalize_obs.load_state_dict(state["obs_normalizer"])
        self.scale_reward.load_state_dict(state["reward_scaler"])
        self.episodes.load_state_dict(state["episodes"])
        self.envs.reset(seed=self.config.seed)
        replayed = np.stack(self.envs.call("restore_replay", state["env_replay"]))
        if not np.array_equal(replayed, np.asarray(state["raw_obs"])):
            sys.stderr.write("warning: replaying the environments did not reproduce their saved state "
                             "(a nondeterministic environment?); training goes on from the replayed state\n")
        self.collector.start(replayed, state["obs"], state["global_step"])
        restore_rng_state(state["rng"], self.device)
        self.iteration = state["iteration"]
        self.global_step, self.elapsed_before = state["global_step"], state["elapsed_s"]
        self.resumes = [*state.get("resumes", []), self.global_step]  # checkpoints before the record have none
        self.checkpointed_iteration = self.iteration  # what the file holds

    def open(self, ran_elsewhere: list[int]) -> None:
        """Opens the TensorBoard log and starts this session's clocks; ``ran_elsewhere`` is the steps from which
        a segment of the run ran on another machine or versions (provenance.json). TrainingStopped, with the
        summary written, when the first observations cannot be trained on."""
        self.ran_elsewhere = list(ran_elsewhere)
        self._open_log()
        if self.unstartable is not None:
            self.end(RunStatus.DIVERGED, f"training could not start: {self.unstartable}")
            self.folder.write_summary(self.summary())
            raise TrainingStopped(self.stop_reason) from self.unstartable

    def _open_log(self) -> None:
        resumed = self.checkpointed_iteration is not None
        # On resume, hide what the previous session logged after its checkpoint (its own update stays).
        writer = self.folder.writer(purge_step=self.global_step + 1 if resumed else None)
        self.writer = self.tracker.mirror(writer)
        self._session_start, self._session_start_step = time.perf_counter(), self.global_step
        self._saved_summary = self.summary()  # of the checkpoint resumed from, or of the start

    # -- what the loop reads and changes -----------------------------------------------------

    @property
    def learning_rate(self) -> float:
        return self.optimizer.param_groups[0]["lr"]

    @learning_rate.setter
    def learning_rate(self, value: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = value

    def collect_rollout(self) -> float:
        """Fills the buffer with the next rollout, counting its steps; the ODE evaluations per forward pass."""
        self.global_step, rollout_nfe = self.collector.collect(self.buffer, self.global_step)
        return rollout_nfe

    def finish_update(self, losses: dict, rollout_nfe: float) -> None:
        """One more update done: counted and logged."""
        self.iteration += 1
        self.log_update(losses, rollout_nfe)

    def end(self, status: str, reason: Optional[str] = None) -> None:
        """The run's status from now on (``RunStatus``), and why it stopped where it did not finish."""
        self.status = status
        if reason is not None:
            self.stop_reason = reason

    # -- clocks and records ----------------------------------------------------------------

    def elapsed(self) -> float:
        return self.elapsed_before + time.perf_counter() - self._session_start

    def sps(self) -> float:
        seconds = time.perf_counter() - self._session_start
        return (self.global_step - self._session_start_step) / seconds if seconds > 0 else 0.0

    def summary(self) -> dict:
        config, total = self.config, self.elapsed()
        return {
            "env_id": config.env_id, "policy": config.policy,
            "solver": config.solver if config.policy == "node" else None,
            "seed": config.seed, "total_timesteps": self.global_step, "planned_timesteps": config.total_timesteps,
            "final_return": self.episodes.mean_return, "final_ep_len": self.episodes.mean_length,
            "episodes": self.episodes.finished, "elapsed_s": total,
            "sps": self.global_step / total if total > 0 else 0.0, "iterations": self.iteration,
            "status": self.status, "reason": self.stop_reason, "resumes": list(self.resumes),
            "ran_elsewhere_from": list(self.ran_elsewhere), "provenance": PROVENANCE_FILE,
            "preset": config.preset, "device": str(self.device), "ode_nfe": self.ode_nfe,
            "run_dir": str(self.folder.path),
        }

    def checkpoint(self) -> None:
        save_checkpoint(self.folder.checkpoint, self.state_dict())
        self.checkpointed_iteration = self.iteration
        self._saved_summary = self.summary()
        self.folder.write_summary(self._saved_summary)

    def final_summary(self) -> dict:
        """The summary a stop leaves: of the state last saved, so that summary.json and checkpoint.pt agree on
        the steps, the episodes and the time (a stop inside an update has already collected steps that no
        checkpoint holds, and a resume repeats them)."""
        saved = self._saved_summary  # of the last checkpoint, or of the start when none has been written
        if self.iteration == saved["iterations"] and self.global_step == saved["total_timesteps"]:
            return self.summary()
        return {**saved, "status": self.status, "reason": self.stop_reason}

    def _log_episode(self, episode_return: float, length: int, step: int) -> None:
        self.writer.add_scalar("charts/episodic_return", episode_return, step)
        self.writer.add_scalar("charts/episodic_length", length, step)

    def log_update(self, losses: dict, rollout_nfe: float) -> None:
        step = self.global_step
        self.writer.add_scalar("charts/learning_rate", self.learning_rate, step)
        for tag, value in losses.items():
            self.writer.add_scalar(tag, value, step)
        self.writer.add_scalar("charts/SPS", self.sps(), step)
        self.writer.add_scalar("charts/elapsed_time", self.elapsed(), step)
        if self.config.policy == "node":
            self.ode_nfe = rollout_nfe
            self.writer.add_scalar("ode/nfe", rollout_nfe, step)

    def record_divergence(self, error: Exception) -> str:
        """Ends the run as diverged, with why (summary.json's reason); returns the message, which names the last
        good checkpoint."""
        kept = (f"the last good checkpoint is {self.folder.checkpoint} (update {self.checkpointed_iteration})"
                if self.checkpointed_iteration is not None else "no checkpoint had been written yet")
        self.end(RunStatus.DIVERGED, f"training stopped at update {self.iteration + 1} (which began after step "
                                     f"{self.global_step:,}): {error}")
        return f"{self.stop_reason}; {kept}"

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.tracker.finish(self.status)
        try:
            self.envs.close()
        except (BrokenPipeError, EOFError, OSError):  # async workers that are already gone
            pass
