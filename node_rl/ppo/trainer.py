"""``train(config)``: the PPO loop, read top to bottom as in CleanRL.

Each iteration collects ``num_steps`` steps from ``num_envs`` environments, computes
GAE advantages, runs the PPO update and logs to the run folder. A checkpoint
(model, optimizer, normalization statistics, RNG states, environment replay state,
step count) is written every ``checkpoint_every`` updates and at the end, so that
``--resume`` continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..solvers import SolverError
from .checkpoint import load_checkpoint, restore_rng_state, rng_state, save_checkpoint
from .collect import RolloutCollector
from .checks import build_agent, checked, resolve_device
from .config import PPOConfig
from .envs import make_vector_env
from .episodes import EpisodeTracker
from .normalization import ObservationNormalizer, RewardScaler
from .progress import Progress
from .rollout import RolloutBuffer
from .run_folder import RunFolder, default_run_dir
from .update import NonFiniteLoss, ppo_update


class TrainingStopped(RuntimeError):
    """Training could not go on (a non-finite loss or ODE state); the last good checkpoint is kept."""


class _InterruptFlag:
    """The first Ctrl-C asks the loop to save and stop after this update; a second one stops at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: leave Ctrl-C alone
            self._previous = None
        return self

    def _handle(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.stderr.write("\ninterrupted: saving a checkpoint after this update (Ctrl-C again to stop now)\n")

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def make_optimizer(agent: torch.nn.Module, learning_rate: float) -> torch.optim.Optimizer:
    """Adam with eps 1e-5 (as in the PPO paper's code). The fused kernel updates every parameter in one
    call: on CPU a step costs about a quarter of the per-parameter loop's, a large share of a minibatch."""
    try:
        return torch.optim.Adam(agent.parameters(), lr=learning_rate, eps=1e-5, fused=True)
    except (RuntimeError, TypeError):  # a device or dtype without the fused kernel
        return torch.optim.Adam(agent.parameters(), lr=learning_rate, eps=1e-5)


def train(config: PPOConfig, *, stop_after_iterations: Optional[int] = None) -> dict:
    """Trains as ``config`` says and returns the summary (also written to ``summary.json``).

    ``config.resume`` continues the run in that folder (see ``checks.resumed_config``).
    ``stop_after_iterations`` ends this session early, with a checkpoint, as an
    interruption would (the run can be resumed to its full budget).
    Raises ValueError for a bad request and ``TrainingStopped`` when training diverges.
    """
    if config.resume and (config.run_dir is None or Path(config.run_dir) != Path(config.resume)):
        raise ValueError("a resumed run continues its own config and folder: build the config with "
                         "node_rl.ppo.resumed_config(run_dir, overrides)")
    config, observation_space, action_space = checked(config)
    device = resolve_device(config.device)
    torch.set_num_threads(config.torch_threads)
    folder = RunFolder(config.run_dir or default_run_dir(config))
    config = dataclasses.replace(config, run_dir=str(folder.path))
    resume = load_checkpoint(folder.checkpoint) if config.resume else None
    if resume is None:
        folder.create(config)

    torch.manual_seed(config.seed)
    envs = make_vector_env(config.env_id, config.num_envs, config.vector, config.max_episode_steps)
    agent = build_agent(config, observation_space, action_space).to(device)
    optimizer = make_optimizer(agent, config.learning_rate)
    obs_size = envs.single_observation_space.shape[0]
    normalize_obs = ObservationNormalizer(obs_size, config.normalize_observation, config.observation_clip)
    scale_reward = RewardScaler(config.num_envs, config.gamma, config.normalize_reward, config.reward_clip)
    episodes = EpisodeTracker(config.num_envs)
    buffer = RolloutBuffer(config.num_steps, config.num_envs, obs_size, device)

    first_iteration, global_step, elapsed_before = 1, 0, 0.0
    writer = None

    def log_episode(episode_return, length, step):
        writer.add_scalar("charts/episodic_return", episode_return, step)
        writer.add_scalar("charts/episodic_length", length, step)

    collector = RolloutCollector(envs, agent, normalize_obs, scale_reward, episodes, config.gamma, device,
                                 on_episode=log_episode)
    if resume is None:
        raw_obs, _ = envs.reset(seed=config.seed)
        collector.start(raw_obs)
    else:
        agent.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        normalize_obs.load_state_dict(resume["obs_normalizer"])
        scale_reward.load_state_dict(resume["reward_scaler"])
        episodes.load_state_dict(resume["episodes"])
        envs.reset(seed=config.seed)
        replayed = np.stack(envs.call("restore_replay", resume["env_replay"]))
        if not np.array_equal(replayed, resume["raw_obs"]):
            sys.stderr.write("warning: replaying the environments did not reproduce their saved state "
                             "(a nondeterministic environment?); training goes on from the replayed state\n")
        collector.start(replayed, resume["obs"])
        restore_rng_state(resume["rng"], device)
        first_iteration, global_step = resume["iteration"] + 1, resume["global_step"]
        elapsed_before = resume["elapsed_s"]

    # Purge what a previous session logged after its checkpoint's step (the checkpoint's own update stays).
    writer = folder.writer(purge_step=global_step + 1 if resume else None)
    progress = Progress(config.num_iterations * config.batch_size, config.progress)
    session_start, session_start_step = time.perf_counter(), global_step
    iteration = completed = first_iteration - 1
    ode_nfe = float("nan")
    status = "running"

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - session_start

    def sps() -> float:
        seconds = time.perf_counter() - session_start
        return (global_step - session_start_step) / seconds if seconds > 0 else 0.0

    def summary() -> dict:
        total = elapsed()
        return {
            "env_id": config.env_id, "policy": config.policy,
            "solver": config.solver if config.policy == "node" else None,
            "seed": config.seed, "total_timesteps": global_step, "planned_timesteps": config.total_timesteps,
            "final_return": episodes.mean_return, "final_ep_len": episodes.mean_length,
            "episodes": episodes.finished, "elapsed_s": total, "sps": global_step / total if total > 0 else 0.0,
            "iterations": completed, "status": status, "preset": config.preset, "device": str(device),
            "ode_nfe": ode_nfe,
        }

    def checkpoint() -> None:
        save_checkpoint(folder.checkpoint, {
            "iteration": completed, "global_step": global_step, "elapsed_s": elapsed(),
            "model": agent.state_dict(), "optimizer": optimizer.state_dict(),
            "obs_normalizer": normalize_obs.state_dict(), "reward_scaler": scale_reward.state_dict(),
            "episodes": episodes.state_dict(), "rng": rng_state(device),
            "env_replay": list(envs.call("replay_state")), "raw_obs": np.array(collector.raw_obs),
            "obs": collector.obs.cpu(),
            "config": dataclasses.asdict(config),
        })

    try:
        with _InterruptFlag() as interrupt:
            for iteration in range(first_iteration, config.num_iterations + 1):
                if config.anneal_lr:
                    fraction = 1.0 - (iteration - 1.0) / config.num_iterations
                    optimizer.param_groups[0]["lr"] = fraction * config.learning_rate

                global_step, rollout_nfe = collector.collect(buffer, global_step)
                with torch.no_grad():
                    last_value = agent.get_value(collector.obs)
                advantages, returns = buffer.advantages(last_value, config.gamma, config.gae_lambda)

                b_obs, b_actions, b_log_probs, b_values = buffer.flat()
                losses = ppo_update(agent, optimizer, b_obs, b_actions, b_log_probs, b_values,
                                    advantages.reshape(-1), returns.reshape(-1), config)
                completed = iteration

                writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
                for tag, value in losses.items():
                    writer.add_scalar(tag, value, global_step)
                writer.add_scalar("charts/SPS", sps(), global_step)
                writer.add_scalar("charts/elapsed_time", elapsed(), global_step)
                if config.policy == "node":
                    ode_nfe = rollout_nfe
                    writer.add_scalar("ode/nfe", ode_nfe, global_step)
                last = iteration == config.num_iterations
                progress.update(global_step, episodes.mean_return, sps(), final=last)

                stopping = interrupt.requested or iteration == stop_after_iterations
                if last or stopping or iteration % config.checkpoint_every == 0:
                    checkpoint()
                    folder.write_summary(summary())
                if stopping and not last:
                    status = "interrupted"
                    break
            else:
                status = "finished"
    except KeyboardInterrupt:  # the second Ctrl-C: the last checkpoint stays as it was
        status = "interrupted"
        raise
    except (NonFiniteLoss, SolverError) as error:
        status = "diverged"
        raise TrainingStopped(f"training stopped at update {iteration} (step {global_step:,}): {error}. "
                              f"The last good checkpoint is {folder.checkpoint}") from error
    except BaseException:
        status = "failed"
        raise
    finally:
        folder.write_summary(summary())
        writer.close()
        envs.close()
    return summary()
