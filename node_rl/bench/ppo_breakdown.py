"""``python -m node_rl.bench ppo --breakdown``: where one PPO update's wall time goes, and the floor under it.

The trainer runs as ``train`` runs it (a real ``TrainingSession`` in a scratch folder). Its
parts are timed by wrapping, on this one session's objects, the calls that do each kind of
work: the env's ``step``, the two normalizers, the agent's rollout forwards, GAE, the update
(less its optimizer steps), the optimizer step, the TensorBoard writer and the checkpoint.
What no wrapper covers (the rollout buffer, the finite checks, episode bookkeeping, the loop
itself) is reported as "trainer, the rest".

The floor is the same work with nothing around it, timed the same way:

- the environment stepped alone, as ``gym.make`` makes it (none of the trainer's wrappers) in the trainer's
  vector env, with pre-drawn random actions;
- the same number of rollout forwards of the same network, on a fixed batch;
- the same number of minibatch gradient steps (forward, the clipped PPO loss, backward, gradient
  clipping, Adam) on fixed random data.

ours / floor is the trainer's time per update over the sum of the three. A fourth figure, outside
the floor, runs the first two together, as a bare rollout loop would: interleaving the simulator
and the network slows both (caches), which no trainer can avoid.
"""

from __future__ import annotations

import contextlib
import dataclasses
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterator

import gymnasium as gym
import torch

from ..ppo import PPOConfig, train
from ..ppo import loop as loop_module
from ..ppo.agent import build_agent, make_optimizer
from ..ppo.checks import checked
from ..ppo.envs import FinalObsSyncVectorEnv
from ..ppo.session import TrainingCallback, TrainingSession
from ..ppo.update import clip_gradients

# The rows of the breakdown, in the order of one iteration.
PARTS = ("env step", "obs + reward normalization", "rollout forward", "GAE", "minibatch forward/backward",
         "optimizer step", "logging", "checkpoint", "trainer, the rest")


class Stopwatch:
    """Seconds per named part, summed over the calls that ``timed`` wraps."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def timed(self, part: str, function: Callable) -> Callable:
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - start
        return wrapper


@contextlib.contextmanager
def _update_timed(watch: Stopwatch) -> Iterator[None]:
    """The loop calls ``ppo_update`` by its module-level name: swapped for a timed one while the
    benchmark runs, and put back after (the benchmark's own process only)."""
    original = loop_module.ppo_update
    loop_module.ppo_update = watch.timed("update, whole", original)
    try:
        yield
    finally:
        loop_module.ppo_update = original


def _instrument(session: TrainingSession, watch: Stopwatch) -> None:
    """Wraps this session's calls, as attributes of its own objects (no class is changed)."""
    collector, agent = session.collector, session.agent
    session.envs.step = watch.timed("env step", session.envs.step)
    collector.normalize_obs = watch.timed("obs + reward normalization", collector.normalize_obs)
    collector.scale_reward = watch.timed("obs + reward normalization", collector.scale_reward)
    rollout_act = collector.rollout_act
    collector.rollout_act = lambda: watch.timed("rollout forward", rollout_act())
    agent.get_value = watch.timed("rollout forward", agent.get_value)  # bootstraps: truncations, the last obs
    session.buffer.advantages = watch.timed("GAE", session.buffer.advantages)
    session.optimizer.step = watch.timed("optimizer step", session.optimizer.step)
    session.writer.add_scalar = watch.timed("logging", session.writer.add_scalar)
    session.checkpoint = watch.timed("checkpoint", session.checkpoint)


def trainer_breakdown(config: PPOConfig, updates: int) -> dict[str, float]:
    """Milliseconds per update of each part of ``PARTS``, and ``"total"``, over ``updates`` updates."""
    watch, clock = Stopwatch(), {}

    class Instrument(TrainingCallback):
        def on_training_start(self, session: TrainingSession) -> None:
            _instrument(session, watch)
            closing = session.close  # the loop's end: what follows (closing the envs and the log) is not timed

            def close():
                clock["end"] = time.perf_counter()
                closing()
            session.close = close
            clock["start"] = time.perf_counter()

    with tempfile.TemporaryDirectory() as scratch, _update_timed(watch):
        train(dataclasses.replace(config, run_dir=str(Path(scratch) / "run")), stop_after_iterations=updates,
              callback=Instrument())
    total = clock["end"] - clock["start"]
    seconds = dict(watch.seconds)
    seconds["minibatch forward/backward"] = seconds.pop("update, whole") - seconds.get("optimizer step", 0.0)
    seconds["trainer, the rest"] = total - sum(seconds.values())
    per_update = {part: 1000 * seconds.get(part, 0.0) / updates for part in PARTS}
    per_update["total"] = 1000 * total / updates
    return per_update


def floor(config: PPOConfig, updates: int) -> dict[str, float]:
    """Milliseconds per update of the same work in bare loops: env stepping, rollout forwards, gradient steps."""
    config, observation_space, action_space = checked(config)
    torch.set_num_threads(config.torch_threads)
    steps, num_envs = config.num_steps * updates, config.num_envs
    result = {}

    envs = _plain_envs(config)
    envs.action_space.seed(config.seed)
    actions = [envs.action_space.sample() for _ in range(steps)]  # drawn before the clock starts
    envs.reset(seed=config.seed)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    result["env step alone"] = time.perf_counter() - start
    envs.close()

    torch.manual_seed(config.seed)
    agent = build_agent(config, observation_space, action_space)
    obs = torch.randn(num_envs, observation_space.shape[0])
    start = time.perf_counter()
    with torch.inference_mode():
        act = agent.rollout_act()
        for _ in range(steps):
            act(obs)
    result["rollout forwards alone"] = time.perf_counter() - start

    result["gradient steps alone"] = _bare_gradient_steps(agent, config, observation_space, updates)
    per_update = {part: 1000 * seconds / updates for part, seconds in result.items()}
    per_update["total"] = sum(per_update.values())
    # Not part of the floor: the env steps and forwards of the first two rows in one loop, as a rollout does
    # them. Interleaved, each runs slower than alone (measured: about 1.8x the env step, 1.4x the forward),
    # so this shows how much of ours - floor no trainer could remove.
    per_update["(env step + forward, interleaved)"] = 1000 * _bare_rollout(agent, config, actions) / updates
    return per_update


def _plain_envs(config: PPOConfig) -> FinalObsSyncVectorEnv:
    """The run's environments as plain Gymnasium makes them, in the trainer's vector env: none of the trainer's
    wrappers (the vector env is part of the floor: stepping the environments needs one)."""
    return FinalObsSyncVectorEnv([lambda: gym.make(config.env_id) for _ in range(config.num_envs)])


def _bare_rollout(agent, config: PPOConfig, actions: list) -> float:
    """Seconds to step plain Gymnasium envs with the network's actions, nothing else in the loop."""
    envs = _plain_envs(config)
    raw_obs, _ = envs.reset(seed=config.seed)
    start = time.perf_counter()
    with torch.inference_mode():
        act = agent.rollout_act()
        for _ in actions:
            action, _, _ = act(torch.from_numpy(raw_obs.astype("float32")))
            raw_obs, *_ = envs.step(agent.to_env(action))
    seconds = time.perf_counter() - start
    envs.close()
    return seconds


def _bare_gradient_steps(agent, config: PPOConfig, observation_space, updates: int) -> float:
    """Seconds for the update's minibatch steps with nothing around them: no diagnostics, no finite checks,
    no host syncs (deliberately its own few lines: update.py's loss carries all three). The gradient
    bookkeeping is the trainer's own (``clip_gradients``, gradients set to None): the floor is no slower than we are."""
    optimizer = make_optimizer(agent, config.learning_rate)
    batch = config.num_steps * config.num_envs
    obs = torch.randn(batch, observation_space.shape[0])
    with torch.no_grad():
        actions, old_log_probs, _, old_values = agent.get_action_and_value(obs)
    advantages, returns = torch.randn(batch), torch.randn(batch)
    parameters = list(agent.parameters())
    start = time.perf_counter()
    for _ in range(updates * config.update_epochs):
        order = torch.randperm(batch)
        for first in range(0, batch, config.minibatch_size):
            index = order[first:first + config.minibatch_size]
            _, log_prob, entropy, value = agent.get_action_and_value(obs[index], actions[index])
            ratio = (log_prob - old_log_probs[index]).exp()
            advantage = advantages[index]
            policy_loss = torch.max(-advantage * ratio,
                                    -advantage * ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)).mean()
            value_loss = 0.5 * ((value - returns[index]) ** 2).mean()
            loss = policy_loss - config.ent_coef * entropy.mean() + config.vf_coef * value_loss
            for parameter in parameters:
                parameter.grad = None
            loss.backward()
            clip_gradients(parameters, config.max_grad_norm)
            optimizer.step()
    return time.perf_counter() - start


def median_parts(rounds: list[dict[str, float]]) -> dict[str, float]:
    """Each part's median over rounds; the total is the median total (not the sum of the medians)."""
    return {part: statistics.median(round_[part] for round_ in rounds) for part in rounds[0]}


def print_breakdown(label: str, ours: dict[str, float], bare: dict[str, float]) -> float:
    """Prints the two tables for one policy; returns ours / floor (of the medians, when given medians)."""
    print(f"\n{label}: one update, milliseconds (share of the update)")
    for part in PARTS:
        print(f"  {part:<34} {ours[part]:9.1f}  ({ours[part] / ours['total']:6.1%})")
    print(f"  {'total':<34} {ours['total']:9.1f}")
    print(f"{label}: the floor, the same work in bare loops, milliseconds per update")
    for part, milliseconds in bare.items():
        print(f"  {part:<34} {milliseconds:9.1f}")
    ratio = ours["total"] / bare["total"]
    print(f"  ours / floor                       {ratio:9.3f}")
    return ratio
