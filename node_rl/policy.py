"""``node_rl.load_policy(run_dir)``: a trained run's policy, for your own control loop.

    policy = node_rl.load_policy("runs/Pendulum-v1__node__rk4__1")
    action = policy.act(obs)            # one raw observation from the environment, or a batch

It is what ``python -m node_rl.evaluate`` runs: the run's networks with its last
checkpoint's weights, and the observation normalization frozen as it was at the end of
training. Nothing in the run folder runs code (the checkpoint loads with
``weights_only=True``, the config is JSON).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Optional, Union

import numpy as np
import torch
from gymnasium import spaces

from .ppo import provenance
from .ppo.agent import build_agent
from .ppo.checkpoint_fields import check_fits_config, reward_scaler_problem
from .ppo.checks import check_checkpoint_fits, checkpoint_must_fit, resolve_device
from .ppo.config import PPOConfig
from .ppo.size_bounds import check_sizes
from .ppo.envs import check_env_id, spaces_of
from .ppo.normalization import ObservationNormalizer, RewardScaler
from .ppo.run_folder import RunFolder

# Sampled actions of a run's policy start from its seed plus this: seeds that training never used
# (``evaluate`` starts its episodes there too).
EVALUATION_SEED_OFFSET = 10_000

VALUE_UNITS = ("training", "env")  # Policy.value's units: the critic's own, or the environment's rewards


@dataclasses.dataclass(frozen=True)
class RewardScaling:
    """How training scaled the rewards the critic learned from: ``divisor`` is what rewards were divided by at
    the end of training (1.0 for a run that did not scale them), or None, with ``problem`` saying why the
    checkpoint holds none."""
    enabled: bool
    divisor: Optional[float] = None
    problem: Optional[str] = None


def saved_reward_scaling(config: PPOConfig, state: dict, checkpoint) -> RewardScaling:
    """The checkpoint's reward-scaling statistics; a damaged or hand-made entry becomes ``problem``, so that
    only ``value(obs, units="env")`` is refused, not the whole policy."""
    if not config.normalize_reward:
        return RewardScaling(enabled=False, divisor=1.0)
    problem = reward_scaler_problem(state)
    if problem is not None:
        return RewardScaling(enabled=True, problem=f"{checkpoint} holds no usable reward-scaling statistics "
                                                   f"({problem})")
    scaler = RewardScaler(1, config.gamma, True, config.reward_clip)  # its epsilon is the trainer's
    scaler.load_state_dict(state["reward_scaler"])
    return RewardScaling(enabled=True, divisor=scaler.divisor())  # finite and positive: var is finite, >= 0


def load_trained(run_dir: str, device: torch.device, warn_if_elsewhere: bool = True):
    """``(config, agent, observation normalizer, observation space, action space, reward scaling)`` from the
    run's config.json and last checkpoint; a one-line ``ValueError`` naming the file for a missing or corrupt one.
    ``warn_if_elsewhere``: one line on stderr when the run was trained on another machine or versions."""
    folder = RunFolder(run_dir)
    config = folder.saved_run_config()  # BadRequest (a ValueError) naming config.json when it is not one
    state = folder.load_checkpoint()  # BadRequest for a missing or unreadable file
    check_checkpoint_fits(config, state, folder)
    check_env_id(config.env_id, read_from=folder.config_file)  # its module only with the user's say-so
    if warn_if_elsewhere:
        provenance.warn_if_elsewhere(folder.path, device, "loading")
    observation_space, action_space = spaces_of(config.env_id, config.max_episode_steps)
    check_fits_config(state, folder.checkpoint, config, observation_space, action_space)
    check_sizes(config, observation_space, action_space)  # an edited hidden=1e12 is one line, not an allocation
    with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten: draw them from no one's RNG
        agent = build_agent(config, observation_space, action_space)
    with checkpoint_must_fit(folder.checkpoint):
        agent.load_state_dict(state["model"])
    agent.to(device).eval()
    normalizer = ObservationNormalizer(int(state["obs"].shape[-1]), config.normalize_observation,
                                       config.observation_clip)
    normalizer.load_state_dict(state["obs_normalizer"])
    reward_scaling = saved_reward_scaling(config, state, folder.checkpoint)
    return config, agent, normalizer, observation_space, action_space, reward_scaling


class Policy:
    """A trained policy. Build it with :func:`load_policy`.

    Attributes:
        config: the ``PPOConfig`` the run was trained with.
        observation_space, action_space: the environment's own spaces (observations are
            taken raw, as ``env.step`` returns them: Dict and Tuple observations too).
        agent: the ``ActorCritic`` itself, in eval mode.
        device: where the networks run.
        reward_scaling: how training scaled rewards (``RewardScaling``), which ``value(obs, units="env")``
            undoes.
    """

    def __init__(self, config: PPOConfig, agent, normalizer: ObservationNormalizer, observation_space: spaces.Space,
                 action_space: spaces.Space, device: torch.device, seed: Optional[int] = None,
                 reward_scaling: Optional[RewardScaling] = None):
        self.config, self.agent, self.normalizer = config, agent, normalizer
        self.reward_scaling = reward_scaling
        self.observation_space, self.action_space, self.device = observation_space, action_space, device
        self.seed(config.seed + EVALUATION_SEED_OFFSET if seed is None else seed)

    def seed(self, seed: int) -> None:
        """Restarts the policy's own random numbers, from which ``act(deterministic=False)`` samples."""
        with self._own_rng(save=False):
            seed_generators(seed, self.device)

    def act(self, obs: object, deterministic: bool = True) -> Union[np.ndarray, np.generic]:
        """The action for one raw observation, or an array of actions for a batch of them.

        ``deterministic=True`` takes the most likely action (what ``evaluate`` takes
        by default); ``False`` samples one, from the policy's own random numbers (seeded by
        ``load_policy``'s ``seed``, or ``seed()``): torch's global RNG, which the caller's own code
        draws from, is left as it was. Box actions are clipped to the action space's bounds, as the
        trainer and ``evaluate`` send them to the environment."""
        rows, single = self._rows(obs)
        with torch.no_grad():
            if deterministic:
                action = self.agent.act_deterministic(rows)
            else:
                with self._own_rng():
                    action = self.agent.act(rows)[0]
        actions = self.agent.to_env(action)
        return actions[0] if single else actions

    @contextlib.contextmanager
    def _own_rng(self, save: bool = True):
        """Torch's global generator (and the device's) holds the policy's state inside, the caller's outside.
        The heads sample from the global generator, as training does (a generator argument through every
        head would change the trainer's draws); swapping states keeps the same draws for the policy."""
        cuda = rng_devices(self.device)
        with torch.random.fork_rng(devices=cuda):
            if save:
                torch.set_rng_state(self._rng_state)
                if cuda:
                    torch.cuda.set_rng_state(self._cuda_rng_state, cuda[0])
            yield
            self._rng_state = torch.get_rng_state()
            self._cuda_rng_state = torch.cuda.get_rng_state(cuda[0]) if cuda else None

    def value(self, obs: object, units: str = "training") -> Union[float, np.ndarray]:
        """The critic's value, the discounted return (the run's ``gamma``) it expects from ``obs``: a float for
        one observation, an array of shape ``(B,)`` for a batch.

        ``units="training"`` (the default) gives it in the units the critic was trained in. With reward
        scaling (``normalize_reward``, on in both presets) those are rewards divided by the running std of the
        discounted return, so the value is far smaller than the environment's returns (on Pendulum, about
        -2.7 where episodes return about -1,100; docs/ppo.md).

        ``units="env"`` gives it in the environment's reward units: the training-units value times the divisor
        saved at the end of training, ``sqrt(var + 1e-8)`` of the discounted return. It is an estimate: the
        divisor drifted while the critic learned (its targets used the divisor of their own update), and
        scaled rewards beyond ``±reward_clip`` were clipped, which the product cannot undo. For a run that did
        not scale rewards both units are the same and the value is returned as is. A ValueError when the
        checkpoint holds no usable statistics, or for other units."""
        if units not in VALUE_UNITS:
            raise ValueError(f"units must be one of {', '.join(map(repr, VALUE_UNITS))}; got {units!r}")
        divisor = 1.0
        if units == "env":
            scaling = self.reward_scaling
            if scaling is None or scaling.divisor is None:
                problem = scaling.problem if scaling is not None else "this policy was built without them"
                raise ValueError(f"cannot give the value in the environment's reward units: {problem}; "
                                 "value(obs) gives it in training units")
            divisor = scaling.divisor
        rows, single = self._rows(obs)
        with torch.no_grad():
            values = self.agent.get_value(rows).cpu().numpy().astype(np.float64) * divisor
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


def rng_devices(device: torch.device) -> list[int]:
    """The CUDA devices whose generator sampling on ``device`` draws from (``fork_rng``'s ``devices``)."""
    if device.type != "cuda":
        return []
    return [device.index if device.index is not None else torch.cuda.current_device()]


def seed_generators(seed: int, device: torch.device) -> None:
    """Seeds the CPU generator and ``device``'s, and no other: ``torch.manual_seed`` would reseed every GPU,
    and ``fork_rng`` restores only those it was given."""
    torch.default_generator.manual_seed(seed)
    for index in rng_devices(device):
        with torch.cuda.device(index):
            torch.cuda.manual_seed(seed)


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


def load_policy(run_dir: str, device: Union[str, torch.device] = "cpu", seed: Optional[int] = None,
                warn_if_elsewhere: bool = True) -> Policy:
    """The trained policy of a run folder written by ``python -m node_rl.ppo``.

    Prints one warning line when the run was trained on another machine or versions (its provenance.json
    names them), since its actions will not match bit for bit here.

    Args:
        run_dir: the run folder (config.json and checkpoint.pt).
        device: ``"cpu"``, ``"cuda"`` or ``"auto"``.
        seed: seeds the policy's own random numbers for ``act(deterministic=False)`` [default: the run's
            seed + 10000, where ``evaluate`` starts].
        warn_if_elsewhere: False leaves the warning out.

    Raises:
        ValueError: a missing or corrupt run folder, config or checkpoint (the message names the file),
            or a device that is not there.
    """
    # ValueError for cuda without CUDA or an unknown name, before any file is read.
    device = resolve_device(device) if isinstance(device, str) else device
    *trained, reward_scaling = load_trained(run_dir, device, warn_if_elsewhere)
    return Policy(*trained, device=device, seed=seed, reward_scaling=reward_scaling)
