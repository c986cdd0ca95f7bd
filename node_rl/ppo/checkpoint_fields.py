"""Every field of a checkpoint, checked before anything uses it.

``torch.load(weights_only=True)`` makes sure a checkpoint holds tensors and plain values only, not that they
are the ones ``TrainingSession.state_dict`` wrote: a crafted or damaged file with ``obs_normalizer='x'``, a
NaN weight or ``global_step=-5`` would end in a traceback deep in a reader, or in a run that trains from
nonsense. Each field has one rule here; the first field that breaks its rule is a one-line ``BadRequest``,
``CHECKPOINT: FIELD should be WHAT, not VALUE``.

- ``check_fields`` needs nothing but the file. ``load_checkpoint`` runs it, so every reader does (a resume,
  ``evaluate``, ``compare --runs`` and ``load_policy``). The number of environments and the observation size
  come from the saved ``obs``, against which every other per-environment field is measured.
- ``check_fits_config`` checks what only the run's config and spaces tell: the steps per update, the number
  of environments, the observation size, the recorded actions. A resume and ``load_policy`` run it.
- ``check_resumable`` adds what only a resume reads: the reward scaler and the CUDA generators' states. The
  reward scaler is left out of the other two because ``load_policy`` reads it leniently: a bad one refuses
  ``value(obs, units="env")`` only (``reward_scaler_problem`` says why), not the whole policy.
"""

from __future__ import annotations

import contextlib
import copy
import math
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from gymnasium import spaces

from .outcomes import BadRequest

# The bit generators an environment's np_random may hold (gymnasium's own is PCG64).
BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
ADAM_SETTINGS = ("params", "lr", "betas", "eps", "weight_decay")


class _Wrong(Exception):
    """A field that breaks its rule (turned into the one-line BadRequest by ``_refusing``)."""

    def __init__(self, name: str, expected: str, shown: str):
        super().__init__(f"{name} should be {expected}, not {shown}")


@contextlib.contextmanager
def _refusing(path: Path):
    try:
        yield
    except _Wrong as wrong:
        raise BadRequest(f"{path}: {wrong}") from None


def check_fields(state: dict, path: Path) -> None:
    """The fields every reader needs, checked against each other (``state`` has every REQUIRED_KEY)."""
    with _refusing(path):
        _check_dict(state["config"], "config", "a dict of the settings it was trained with")
        _count(state["iteration"], "iteration")
        global_step = _count(state["global_step"], "global_step")
        _number(state["elapsed_s"], "elapsed_s", "a non-negative finite number of seconds")
        _check_resumes(state.get("resumes", []), global_step)  # checkpoints before the record have none
        _check_model(state["model"])
        _check_optimizer(state["optimizer"])
        obs = _tensor(state["obs"], "obs", "float32", ndim=2, shape_text="(environments, observation size)")
        num_envs, size = obs.shape
        _tensor(state["raw_obs"], "raw_obs", "real", tuple(obs.shape), finite=False)
        _check_running_stats(state["obs_normalizer"], "obs_normalizer", (size,))
        _check_episodes(state["episodes"], num_envs)
        _check_rng(state["rng"])
        _check_env_replay(state["env_replay"], num_envs)


def check_fits_config(state: dict, path: Path, config, observation_space, action_space) -> None:
    """The fields that the run's config and spaces describe (``state`` has passed ``check_fields``)."""
    with _refusing(path):
        iteration, batch = state["iteration"], config.batch_size
        if state["global_step"] != iteration * batch:
            raise _Wrong("global_step", f"iteration x batch size = {iteration} x {batch} = {iteration * batch}",
                         _shown(state["global_step"]))
        shape = (config.num_envs, spaces.flatdim(observation_space))
        if tuple(state["obs"].shape) != shape:
            raise _Wrong("obs", f"of shape {shape} (num_envs {shape[0]}, and {config.env_id}'s {shape[1]} "
                         "observation values)", _shown(state["obs"]))
        for index, replay in enumerate(state["env_replay"]):
            for step, action in enumerate(replay["actions"]):
                if not _is_action(action, action_space):
                    raise _Wrong(f"env_replay[{index}].actions[{step}]", f"an action of {action_space}",
                                 _shown(action))


def check_resumable(state: dict, path: Path, config, observation_space, action_space, device: torch.device) -> None:
    """Everything a resume reads: ``check_fits_config``, the reward scaler and the CUDA generators' states."""
    check_fits_config(state, path, config, observation_space, action_space)
    problem = reward_scaler_problem(state)
    if problem is not None:
        raise BadRequest(f"{path}: {problem}")
    cuda = state["rng"].get("cuda")
    if device.type == "cuda" and cuda is not None:  # restored only then (checkpoint.restore_rng_state)
        with _refusing(path):
            _check_cuda_rng(cuda)


def reward_scaler_problem(state: dict) -> Optional[str]:
    """What is wrong with the checkpoint's reward scaler, as ``FIELD should be WHAT, not VALUE``; None if
    nothing is."""
    try:
        scaler = _check_dict(state["reward_scaler"], "reward_scaler", "a dict with stats and discounted_return",
                             ("stats", "discounted_return"))
        _check_running_stats(scaler["stats"], "reward_scaler.stats", ())
        _tensor(scaler["discounted_return"], "reward_scaler.discounted_return", "float", (state["obs"].shape[0],))
    except _Wrong as wrong:
        return str(wrong)
    return None


# -- the fields -------------------------------------------------------------------------------------

def _check_resumes(resumes, global_step: int) -> None:
    expected = "a list of the steps each later session resumed from"
    if not isinstance(resumes, list):
        raise _Wrong("resumes", expected, _shown(resumes))
    for index, step in enumerate(resumes):
        low = resumes[index - 1] if index else 0
        if not _is_int(step) or not low <= step <= global_step:
            raise _Wrong(f"resumes[{index}]", f"an integer from {low} to global_step ({global_step})", _shown(step))


def _check_model(model) -> None:
    if not isinstance(model, dict) or not model:
        raise _Wrong("model", "a dict of the networks' tensors", _shown(model))
    for name, tensor in model.items():
        if not isinstance(name, str):
            raise _Wrong("model", "a dict keyed by parameter names", f"one with the key {_shown(name)}")
        _tensor(tensor, f"model[{name!r}]", "any", None)


def _check_optimizer(optimizer) -> None:
    optimizer = _check_dict(optimizer, "optimizer", "a dict with state and param_groups", ("state", "param_groups"))
    moments = _check_dict(optimizer["state"], "optimizer.state", "a dict of each parameter's moments")
    for index, entry in moments.items():
        if not _is_int(index) or index < 0:
            raise _Wrong("optimizer.state", "a dict keyed by parameter indices", f"one with the key {_shown(index)}")
        entry = _check_dict(entry, f"optimizer.state[{index}]", "a dict of tensors")
        for key, value in entry.items():
            name = f"optimizer.state[{index}][{key!r}]"
            if key == "step":  # Adam's count of updates: a 0-d tensor (a number in older torch)
                if isinstance(value, torch.Tensor):
                    _tensor(value, name, "float", (), non_negative=True)
                else:
                    _number(value, name, "a non-negative finite number")
            else:
                _tensor(value, name, "float", None)
    groups = optimizer["param_groups"]
    if not isinstance(groups, list) or not groups:
        raise _Wrong("optimizer.param_groups", "a non-empty list of dicts", _shown(groups))
    for index, group in enumerate(groups):
        name = f"optimizer.param_groups[{index}]"
        group = _check_dict(group, name, f"a dict with {', '.join(ADAM_SETTINGS)}", ADAM_SETTINGS)
        params = group["params"]
        if not isinstance(params, list) or not all(_is_int(p) and p >= 0 for p in params):
            raise _Wrong(f"{name}['params']", "a list of parameter indices", _shown(params))
        _number(group["lr"], f"{name}['lr']", "a non-negative finite number")
        _number(group["weight_decay"], f"{name}['weight_decay']", "a non-negative finite number")
        if _number(group["eps"], f"{name}['eps']", "a positive finite number") <= 0:
            raise _Wrong(f"{name}['eps']", "a positive finite number", _shown(group["eps"]))
        betas = group["betas"]
        if not (isinstance(betas, (list, tuple)) and len(betas) == 2
                and all(_is_number(b) and 0 <= b < 1 for b in betas)):
            raise _Wrong(f"{name}['betas']", "two numbers in [0, 1)", _shown(betas))


def _check_running_stats(stats, name: str, shape: tuple) -> None:
    """``normalization.RunningMeanStd.state_dict()``: a scalar's mean and var may be numbers (NumPy scalars
    saved as Python floats) or 0-d tensors (the initial arrays)."""
    stats = _check_dict(stats, name, "a dict with mean, var and count", ("mean", "var", "count"))
    for key, non_negative in (("mean", False), ("var", True)):
        value, field = stats[key], f"{name}.{key}"
        if shape != ():
            _tensor(value, field, "float", shape, non_negative=non_negative)
            continue
        expected = f"a {'non-negative ' * non_negative}finite number"
        if isinstance(value, torch.Tensor) and value.is_floating_point() and value.shape == ():
            value = value.item()
        _number(value, field, expected, signed=not non_negative)
    if _number(stats["count"], f"{name}.count", "a positive finite number") <= 0:
        raise _Wrong(f"{name}.count", "a positive finite number", _shown(stats["count"]))


def _check_episodes(episodes, num_envs: int) -> None:
    """``episodes.EpisodeTracker.state_dict()``."""
    episodes = _check_dict(episodes, "episodes", "a dict with returns, lengths, finished, recent_returns and "
                           "recent_lengths", ("returns", "lengths", "finished", "recent_returns", "recent_lengths"))
    _tensor(episodes["returns"], "episodes.returns", "float", (num_envs,))
    _tensor(episodes["lengths"], "episodes.lengths", "integer", (num_envs,), non_negative=True)
    finished = _count(episodes["finished"], "episodes.finished")
    returns, lengths = episodes["recent_returns"], episodes["recent_lengths"]
    if not isinstance(returns, list):  # any length: the tracker keeps the last RECENT of them
        raise _Wrong("episodes.recent_returns", "a list of numbers", _shown(returns))
    for index, value in enumerate(returns):
        _number(value, f"episodes.recent_returns[{index}]", "a finite number", signed=True)
    if not isinstance(lengths, list) or len(lengths) != len(returns):
        raise _Wrong("episodes.recent_lengths", f"a list as long as episodes.recent_returns ({len(returns)})",
                     _shown(lengths))
    for index, value in enumerate(lengths):
        if not _is_int(value) or value < 1:
            raise _Wrong(f"episodes.recent_lengths[{index}]", "a positive integer", _shown(value))
    if finished < len(returns):
        raise _Wrong("episodes.finished", f"at least {len(returns)}, the episodes in episodes.recent_returns",
                     _shown(finished))


def _check_rng(rng) -> None:
    rng = _check_dict(rng, "rng", "a dict with the torch generator's state", ("torch",))
    cpu = torch.get_rng_state()
    state = _tensor(rng["torch"], "rng['torch']", "uint8", tuple(cpu.shape))
    try:
        with torch.random.fork_rng(devices=[]):  # tried on the generator itself, then put back
            torch.set_rng_state(state)
    except RuntimeError as error:  # "Invalid mt19937 state"
        raise _Wrong("rng['torch']", "a state torch's CPU generator accepts", f"one it refuses ({error})") from None
    if "cuda" in rng:
        cuda = rng["cuda"]
        if not isinstance(cuda, list):
            raise _Wrong("rng['cuda']", "a list of each CUDA device's generator state", _shown(cuda))
        for index, device_state in enumerate(cuda):
            _tensor(device_state, f"rng['cuda'][{index}]", "uint8", None, ndim=1)


def _check_cuda_rng(cuda: list) -> None:
    """Against this machine's devices, as ``torch.cuda.set_rng_state_all`` will set them: one state a device."""
    if len(cuda) > torch.cuda.device_count():
        raise _Wrong("rng['cuda']", f"at most {torch.cuda.device_count()} states, one per CUDA device here",
                     _shown(cuda))
    for index, device_state in enumerate(cuda):
        _tensor(device_state, f"rng['cuda'][{index}]", "uint8", tuple(torch.cuda.get_rng_state(index).shape))


def _check_env_replay(replays, num_envs: int) -> None:
    """``envs.EpisodeReplay.replay_state()`` of each environment."""
    if not isinstance(replays, list) or len(replays) != num_envs:
        raise _Wrong("env_replay", f"a list of {num_envs} environments' replay states (one per row of obs)",
                     _shown(replays))
    for index, replay in enumerate(replays):
        name = f"env_replay[{index}]"
        replay = _check_dict(replay, name, "a dict with start and actions", ("start", "actions"))
        start = _check_dict(replay["start"], f"{name}.start", "a dict with seed, options and rng_state",
                            ("seed", "options", "rng_state"))
        seed = start["seed"]
        if seed is not None and not (_is_int(seed) and seed >= 0):
            raise _Wrong(f"{name}.start.seed", "a non-negative integer or None", _shown(seed))
        if start["options"] is not None:
            _check_dict(start["options"], f"{name}.start.options", "a dict or None")
        if seed is None or start["rng_state"] is not None:  # an unseeded reset is replayed from its generator
            _check_bit_generator_state(start["rng_state"], f"{name}.start.rng_state")
        actions = replay["actions"]
        if not isinstance(actions, list):
            raise _Wrong(f"{name}.actions", "a list of the actions since the episode began", _shown(actions))
        for step, action in enumerate(actions):
            if not isinstance(action, torch.Tensor):
                raise _Wrong(f"{name}.actions[{step}]", "a tensor", _shown(action))


def _check_bit_generator_state(state, name: str) -> None:
    expected = f"the state of a NumPy bit generator ({', '.join(BIT_GENERATORS)})"
    kind = state.get("bit_generator") if isinstance(state, dict) else None
    if kind not in BIT_GENERATORS:
        raise _Wrong(name, expected, _shown(state))
    try:
        getattr(np.random, kind)().state = copy.deepcopy(state)  # a fresh generator: nothing else changes
    except Exception:  # NumPy's setters raise TypeError, ValueError, KeyError or OverflowError, by what is wrong
        raise _Wrong(name, expected, f"{_shown(state)}, which {kind} refuses") from None


# -- values ------------------------------------------------------------------------------------------

def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _count(value, name: str) -> int:
    if not _is_int(value) or value < 0:
        raise _Wrong(name, "a non-negative integer", _shown(value))
    return value


def _number(value, name: str, expected: str, signed: bool = False) -> float:
    """A finite number, non-negative unless ``signed``."""
    if not _is_number(value) or not math.isfinite(value) or (value < 0 and not signed):
        raise _Wrong(name, expected, _shown(value))
    return value


def _is_action(action: torch.Tensor, action_space) -> bool:
    try:
        return bool(action_space.contains(action.numpy()))
    except (TypeError, ValueError, RuntimeError):  # a dtype NumPy lacks (bfloat16), a shape the space cannot take
        return False


def _check_dict(value, name: str, expected: str, keys: tuple = ()) -> dict:
    if not isinstance(value, dict) or any(key not in value for key in keys):
        raise _Wrong(name, expected, _shown(value))
    return value


_KINDS = {"float": torch.Tensor.is_floating_point,
          "integer": lambda t: not (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool),
          "float32": lambda t: t.dtype == torch.float32, "uint8": lambda t: t.dtype == torch.uint8,
          "real": lambda t: not t.is_complex(), "any": lambda t: True}
_MAY_BE_INEXACT = ("float", "float32", "real", "any")  # kinds whose values can be nan or inf


def _tensor(value, name: str, kind: str, shape: Optional[tuple] = None, *, ndim: Optional[int] = None,
            shape_text: Optional[str] = None, finite: bool = True, non_negative: bool = False) -> torch.Tensor:
    """A tensor of ``kind`` (a key of _KINDS) and ``shape`` (None: any; or ``ndim`` sizes, none of them 0,
    which ``shape_text`` describes), finite and non-negative as asked."""
    finite = finite and kind in _MAY_BE_INEXACT
    words = ["finite"] * finite + ["non-negative"] * non_negative + [kind] * (kind not in ("real", "any"))
    of_shape = f" of shape {shape_text or shape}" if shape is not None or shape_text else ""
    expected = f"a {' '.join(words + ['tensor'])}{of_shape}"
    if (not isinstance(value, torch.Tensor) or not _KINDS[kind](value)
            or (shape is not None and tuple(value.shape) != shape)
            or (ndim is not None and (value.dim() != ndim or 0 in value.shape))):
        raise _Wrong(name, expected, _shown(value))
    problems = []
    if finite and (value.is_floating_point() or value.is_complex()) and not bool(torch.isfinite(value).all()):
        problems.append("nan" if bool(torch.isnan(value).any()) else "inf")
    if non_negative and value.dtype != torch.bool and bool((value < 0).any()):
        problems.append("negative values")
    if problems:
        raise _Wrong(name, expected, f"{_shown(value)} holding {' and '.join(problems)}")
    return value


def _shown(value) -> str:
    """A value as a message shows it: a tensor by its dtype and shape, a container by its size, else its repr
    cut short."""
    if isinstance(value, torch.Tensor):
        dtype = str(value.dtype).removeprefix("torch.")
        return f"{'an' if dtype.startswith('int') else 'a'} {dtype} tensor of shape {tuple(value.shape)}"
    if isinstance(value, dict):
        keys = list(value)
        if not keys:
            return "an empty dict"
        listed = ", ".join(map(repr, keys[:5])) + (", ..." if len(keys) > 5 else "")
        return f"a dict with the keys {listed}"
    if isinstance(value, (list, tuple)):
        kind = type(value).__name__
        return f"an empty {kind}" if not value else f"a {kind} of {len(value)} item{'s' * (len(value) != 1)}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
