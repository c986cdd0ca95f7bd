"""``node_rl.load_policy(run_dir)``: a trained run's policy, for your own control loop.

    policy = node_rl.load_policy("runs/Pendulum-v1__node__rk4__1")
    action = policy.act(obs)            # one raw observation from the environment, or a batch

It is what ``python -m node_rl.evaluate`` runs: the run's networks with its last
checkpoint's weights, and the observation normalization frozen as it was at the end of
training. Nothing in the run folder runs code (the checkpoint loads with
``weights_only=True``, the config is JSON).
"""

from __future__ import annotations

from typing import Union

import numpy as np
import torch
from gymnasium import spaces

from .ppo.agent import build_agent
from .ppo.checks import check_checkpoint_fits, checkpoint_must_fit, resolve_device
from .ppo.config import PPOConfig
from .ppo.envs import check_env_id, spaces_of
from .ppo.normalization import ObservationNormalizer
from .ppo.run_folder import RunFolder


def load_trained(run_dir: str, device: torch.device):
    """``(config, agent, observation normalizer, observation space, action space)`` from the run's
    config.json and last checkpoint; a one-line ``ValueError`` naming the file for a missing or corrupt one."""
    folder = RunFolder(run_dir)
    config = folder.saved_run_config()  # BadRequest (a ValueError) naming config.json when it is not one
    state = folder.load_checkpoint()  # BadRequest for a missing or unreadable file
    check_checkpoint_fits(config, state, folder)
    check_env_id(config.env_id)
    observation_space, action_space = spaces_of(config.env_id, config.max_episode_steps)
    with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten: draw them from no one's RNG
        agent = build_agent(config, observation_space, action_space)
    with checkpoint_must_fit(folder.checkpoint):
        agent.load_state_dict(state["model"])
    agent.to(device).eval()
    normalizer = ObservationNormalizer(int(state["obs"].shape[-1]), config.normalize_observation,
                                       config.observation_clip)
    normalizer.load_state_dict(state["obs_normalizer"])
    return config, agent, normalizer, observation_space, action_space


class Policy:
    """A trained policy. Build it with :func:`load_policy`.

    Attributes:
        config: the ``PPOConfig`` the run was trained with.
        observation_space, action_space: the environment's own spaces (observations are
            taken raw, as ``env.step`` returns them: Dict and Tuple observations too).
        agent: the ``ActorCritic`` itself, in eval mode.
        device: where the networks run.
    """

    def __init__(self, config: PPOConfig, agent, normalizer: ObservationNormalizer, observation_space: spaces.Space,
                 action_space: spaces.Space, device: torch.device):
        self.config, self.agent, self.normalizer = config, agent, normalizer
        self.observation_space, self.action_space, self.device = observation_space, action_space, device

    def act(self, obs, deterministic: bool = True):
        """The action for one raw observation, or an array of actions for a batch of them.

        ``deterministic=True`` takes the most likely action (what ``evaluate --deterministic``
        takes); ``False`` samples one, from torch's global RNG. Box actions are clipped to the
        action space's bounds, as the trainer and ``evaluate`` send them to the environment."""
        rows, single = self._rows(obs)
        with torch.no_grad():
            action = self.agent.act_deterministic(rows) if deterministic else self.agent.act(rows)[0]
        actions = self.agent.to_env(action)
        return actions[0] if single else actions

    def value(self, obs):
        """The critic's value: a float for one observation, an array of shape ``(B,)`` for a batch."""
        rows, single = self._rows(obs)
        with torch.no_grad():
            values = self.agent.get_value(rows).cpu().numpy().astype(np.float64)
        return float(values[0]) if single else values

    def normalized(self, obs) -> np.ndarray:
        """Observations as the networks see them: flattened, then normalized with the saved statistics."""
        rows, _ = self._rows(obs)
        return rows.cpu().numpy()

    def _rows(self, obs) -> tuple[torch.Tensor, bool]:
        flat, single = flatten_observations(self.observation_space, obs)
        return torch.from_numpy(self.normalizer(flat, update=False)).to(self.device), single

    def __repr__(self) -> str:
        return (f"Policy({self.config.env_id}, policy={self.config.policy}, solver={self.config.solver}, "
                f"observation_space={self.observation_space}, action_space={self.action_space})")


def flatten_observations(space: spaces.Space, obs) -> tuple[np.ndarray, bool]:
    """``(rows of shape (B, flatdim), whether obs was one observation)``; ValueError for anything else."""
    size = spaces.flatdim(space)
    if isinstance(space, spaces.Box):
        array = np.asarray(obs, dtype=np.float64)
        if array.shape == space.shape:
            return array.reshape(1, size), True
        if array.ndim == len(space.shape) + 1 and array.shape[1:] == space.shape:
            return array.reshape(len(array), size), False
        raise ValueError(f"observation of shape {array.shape} does not fit {space}: give one of shape "
                         f"{space.shape} or a batch of shape (B, {', '.join(map(str, space.shape))})")
    if _is_one(space, obs):
        return np.asarray(spaces.flatten(space, obs), dtype=np.float64).reshape(1, size), True
    try:
        batch = list(obs)
    except TypeError:
        batch = None
    if batch and all(_is_one(space, item) for item in batch):
        return np.stack([np.asarray(spaces.flatten(space, item), dtype=np.float64) for item in batch]), False
    raise ValueError(f"{obs!r} is neither an observation of {space} nor a batch (a sequence) of them")


def _is_one(space: spaces.Space, obs) -> bool:
    try:
        return bool(space.contains(obs)) or (isinstance(space, spaces.Discrete) and np.ndim(obs) == 0
                                               and space.contains(np.int64(obs)))
    except (TypeError, ValueError, AttributeError, KeyError):
        return False


def load_policy(run_dir: str, device: Union[str, torch.device] = "cpu") -> Policy:
    """The trained policy of a run folder written by ``python -m node_rl.ppo``.

    Args:
        run_dir: the run folder (config.json and checkpoint.pt).
        device: ``"cpu"``, ``"cuda"`` or ``"auto"``.

    Raises:
        ValueError: a missing or corrupt run folder, config or checkpoint (the message names the file),
            or a device that is not there.
    """
    # ValueError for cuda without CUDA or an unknown name, before any file is read.
    device = resolve_device(device) if isinstance(device, str) else device
    return Policy(*load_trained(run_dir, device), device=device)
