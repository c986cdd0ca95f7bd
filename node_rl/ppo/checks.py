"""Everything about a run's request that can be checked before training starts.

Each problem is a ``BadRequest`` (a ValueError) whose message says what was wrong
and what is allowed; the command line prints it as one line and exits with status 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from pathlib import Path
from typing import Mapping

import torch

from .agent import build_agent
from .config import DEVICES, LOCATION_FIELDS, POLICIES, RESUMABLE_OVERRIDES, VECTOR_MODES, PPOConfig
from .envs import allow_import, check_env_id, default_preset, spaces_of
from .outcomes import BadRequest
from .run_folder import RunFolder
from .size_bounds import check_counts, check_sizes
from .tracking import check_tracking
from ..dataclass_cli import flag
from .wording import it_or_them, only_apply


POSITIVE_INTS = ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs", "hidden",
                 "latent_dim", "ode_hidden", "checkpoint_every", "torch_threads")
POSITIVE_FLOATS = ("learning_rate", "clip_coef", "max_grad_norm", "observation_clip", "reward_clip", "ode_t1",
                   "rtol", "atol")
NON_NEGATIVE_FLOATS = ("ent_coef", "vf_coef")


DEFAULT_ODE_STEPS = 1

# Settings of the neural-ODE torso: an MLP run would ignore them.
NODE_ONLY = ("solver", "latent_dim", "ode_hidden", "ode_steps", "ode_t1", "rtol", "atol", "adjoint",
             "separate_torsos")
# Settings that only an adaptive or implicit solver reads (a fixed-step explicit one ignores them).
TOLERANCES = ("rtol", "atol")
# A clip that only applies when its normalization is on.
CLIP_NEEDS = {"reward_clip": "normalize_reward", "observation_clip": "normalize_observation"}


def _solver_info(name: str):
    from .. import solvers
    try:
        return solvers.info(name)
    except ValueError as error:  # an unknown name: the message lists every method
        raise BadRequest(str(error)) from None


def _choice(name: str, value, allowed) -> None:
    if value not in allowed:
        raise BadRequest(f"{flag(name)} must be one of {', '.join(allowed)}; got {value!r}")


def _check_numbers(config: PPOConfig) -> None:
    optional_ints = tuple(name for name in ("ode_steps", "max_episode_steps") if getattr(config, name) is not None)
    for name in POSITIVE_INTS + optional_ints:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise BadRequest(f"{flag(name)} must be a positive integer; got {value!r}")
    if isinstance(config.seed, bool) or not isinstance(config.seed, int) or config.seed < 0:
        raise BadRequest(f"--seed must be a non-negative integer; got {config.seed!r}")
    check_counts(config)  # the caps of counts whose size is time, not memory (size_bounds)
    for name in POSITIVE_FLOATS + NON_NEGATIVE_FLOATS + (("target_kl",) if config.target_kl is not None else ()):
        value = getattr(config, name)
        lower_ok = (value >= 0) if name in NON_NEGATIVE_FLOATS else (value > 0)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and lower_ok):
            bound = "non-negative" if name in NON_NEGATIVE_FLOATS else "positive"
            raise BadRequest(f"{flag(name)} must be a {bound} finite number; got {value!r}")
    for name in ("gamma", "gae_lambda"):
        value = getattr(config, name)
        if not 0 <= value <= 1:
            raise BadRequest(f"{flag(name)} must lie in [0, 1]; got {value!r}")


def _check_batch(config: PPOConfig) -> None:
    if config.batch_size % config.num_minibatches:
        raise BadRequest(f"--num-minibatches {config.num_minibatches} does not divide the batch of "
                         f"{config.batch_size} (num_envs {config.num_envs} x num_steps {config.num_steps})")
    if config.norm_adv and config.minibatch_size < 2:
        raise BadRequest(f"minibatches of {config.minibatch_size} sample cannot normalize advantages; use fewer "
                         f"--num-minibatches (the batch is {config.batch_size}) or --no-norm-adv")
    if config.total_timesteps < config.batch_size:
        raise BadRequest(f"--total-timesteps {config.total_timesteps} is less than one batch "
                         f"({config.batch_size} = num_envs x num_steps)")


def explicit_settings(config: PPOConfig) -> set:
    """The fields set to something other than their default (what a Python caller chose)."""
    return {field.name for field in dataclasses.fields(PPOConfig)
            if field.default is not dataclasses.MISSING and getattr(config, field.name) != field.default}


def check_nothing_ignored(config: PPOConfig, explicit) -> None:
    """Refuses a setting in ``explicit`` that this run would silently ignore. ``config`` is resolved."""
    explicit = set(explicit)
    if config.policy == "mlp":
        ignored = [name for name in NODE_ONLY if name in explicit]
        if ignored:
            them = it_or_them(ignored)
            raise BadRequest(f"{only_apply(map(flag, ignored))} to --policy node (the neural-ODE torso); "
                             f"--policy mlp would ignore {them}: drop {them} or use --policy node")
        return
    solver = _solver_info(config.solver)
    if not (solver.adaptive or solver.implicit):
        ignored = [name for name in TOLERANCES if name in explicit]
        if ignored:
            raise BadRequest(f"{only_apply(map(flag, ignored))} to adaptive or implicit solvers; "
                             f"{config.solver} takes fixed steps (set --ode-steps instead)")
    for clip, switch in CLIP_NEEDS.items():
        if clip in explicit and not getattr(config, switch):
            raise BadRequest(f"{flag(clip)} only applies with {flag(switch)}, which is off for this run")


def resolve_device(name: str) -> torch.device:
    _choice("device", name, DEVICES)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise BadRequest("--device cuda was asked for but torch sees no CUDA device; use --device cpu or auto")
    return torch.device(name)


def checked(config: PPOConfig, explicit=None):
    """``(resolved config, observation space, action space)``, or ValueError for the first problem found.

    ``explicit``: the settings the user gave (the command line's flags); by default those that differ
    from their defaults. One that this run would ignore is refused."""
    # A resumed run's id comes from its config.json, which may import a module only with the user's say-so.
    check_env_id(config.env_id, Path(config.resume) / "config.json" if config.resume else None)
    _choice("policy", config.policy, POLICIES)
    _choice("vector", config.vector, VECTOR_MODES)
    explicit = explicit_settings(config) if explicit is None else explicit
    check_tracking(config, explicit)
    config = config.resolve(config.preset or default_preset(config.env_id))
    check_nothing_ignored(config, explicit)
    if config.policy == "node" and config.ode_steps is None and not _solver_info(config.solver).adaptive:
        # One step over [0, t1] keeps NODE-PPO's cost near plain PPO's; each further rk4 step adds four
        # field evaluations to every forward pass (see node_rl.bench.ppo).
        config = dataclasses.replace(config, ode_steps=DEFAULT_ODE_STEPS)
    _check_numbers(config)
    _check_batch(config)
    resolve_device(config.device)
    observation_space, action_space = spaces_of(config.env_id, config.max_episode_steps)
    try:
        # Before the networks are built: a size this machine cannot hold would fail in the building.
        check_sizes(config, observation_space, action_space, explicit=explicit)
        build_agent(config, observation_space, action_space)  # unsupported spaces, bad ODE controls
    except (ValueError, TypeError) as error:
        raise BadRequest(str(error)) from None
    return config, observation_space, action_space




def check_checkpoint_fits(config: PPOConfig, state: dict, folder: RunFolder) -> None:
    """config.json must describe the run that wrote the checkpoint (an edited env_id or hidden would build
    other networks, or the same shapes on another task), except for what a resume may change."""
    trained_with = state["config"]
    if not isinstance(trained_with, dict):
        raise BadRequest(f"{folder.checkpoint} is not a complete node-rl checkpoint: its config is not a dict")
    for field in dataclasses.fields(PPOConfig):
        name = field.name
        if name in RESUMABLE_OVERRIDES or name in LOCATION_FIELDS:
            continue
        if trained_with.get(name) != getattr(config, name):
            raise BadRequest(f"{folder.config_file} says {name}={getattr(config, name)!r}, but {folder.checkpoint} "
                             f"was trained with {name}={trained_with.get(name)!r}: config.json was edited, or the "
                             "two files come from different runs")


@contextlib.contextmanager
def checkpoint_must_fit(checkpoint: Path):
    """Loading a checkpoint's states into networks built from config.json: a mismatch is a BadRequest."""
    try:
        yield
    except (RuntimeError, KeyError, ValueError) as error:  # other shapes, missing entries, a damaged state
        raise BadRequest(f"{checkpoint} does not fit the networks config.json describes: "
                         f"{str(error).strip().splitlines()[0]}") from None


def check_budget_covers(config: PPOConfig, state: dict) -> None:
    """A resume may extend the budget, never cut it below what was trained (config.json would lose it)."""
    trained = state["global_step"]
    if config.total_timesteps < trained:
        raise BadRequest(f"--total-timesteps {config.total_timesteps:,} is less than the {trained:,} steps this run "
                         "has already trained; a resume can only keep or extend the budget")


def resumed_config(run_dir: str, overrides: Mapping[str, object]) -> PPOConfig:
    """The saved config of the run in ``run_dir``, with the few settings that may change on resuming."""
    folder = RunFolder(run_dir)
    saved = folder.saved_config()
    if not os.path.lexists(folder.checkpoint):  # anything else at the name (a link, a FIFO) is refused on reading
        raise BadRequest(f"{run_dir} has no checkpoint to resume from")
    for name, value in overrides.items():
        if name not in RESUMABLE_OVERRIDES and value != saved.get(name):
            raise BadRequest(f"{flag(name)} cannot change when resuming (the run has "
                             f"{name}={saved.get(name)!r}); only {', '.join(RESUMABLE_OVERRIDES)} can")
    if "env_id" in overrides and ":" in saved["env_id"]:  # the user named the environment again: they vouch
        allow_import(saved["env_id"].rpartition(":")[0])  # for its module's import
    allowed = {k: v for k, v in overrides.items() if k in RESUMABLE_OVERRIDES}
    return PPOConfig.from_saved({**saved, **allowed, "resume": str(run_dir), "run_dir": str(run_dir)})
