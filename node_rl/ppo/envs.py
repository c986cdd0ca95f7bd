"""The vectorized environments a run trains on, and how their state survives a restart.

Environments autoreset in the same step (``AutoresetMode.SAME_STEP``): when an
episode ends, ``step`` returns the next episode's first observation and puts the
true last one in ``info["final_obs"]``, which is what a time-limit truncation
must bootstrap from.

A simulator's state cannot be saved generically (Box2D worlds do not pickle), so
each environment keeps what rebuilds it: the RNG state its current episode was
reset from and the actions taken since (``EpisodeReplay``). Gymnasium environments
are deterministic given both, so replaying them restores the state exactly.
"""

from __future__ import annotations

import copy
import difflib
import importlib
import os
import sys
from pathlib import Path
from typing import Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import concatenate, iterate

from .outcomes import BadRequest
from .interrupt import ignore_interrupts_in_worker

MUJOCO_ENTRY_POINT = "gymnasium.envs.mujoco"


# Modules a run folder's ``module:EnvId`` may import, by the user's say-so: a comma-separated list in this
# environment variable, or the command lines' --allow-import (``allow_import``).
ALLOW_IMPORT_VARIABLE = "NODE_RL_ALLOW_IMPORT"
_allowed_by_caller: set = set()


def allow_import(*modules: str) -> None:
    """Lets run folders' ``module:EnvId`` import these modules in this process (what ``--allow-import`` says)."""
    _allowed_by_caller.update(modules)


def add_allow_import(parser) -> None:
    """The ``--allow-import MODULE`` flag of the commands that read run folders (``allow_import`` its value)."""
    parser.add_argument("--allow-import", action="append", default=[], metavar="MODULE",
                        help="let the run folders' module:EnvId environments import MODULE (repeatable; also "
                             f"${ALLOW_IMPORT_VARIABLE}=MODULE,...): a run folder alone never imports code")


def _import_allowed(module: str) -> bool:
    from_variable = {name.strip() for name in os.environ.get(ALLOW_IMPORT_VARIABLE, "").split(",")}
    # A module imported already runs no code when imported again.
    return module in sys.modules or module in _allowed_by_caller or module in from_variable


def check_import_allowed(env_id, read_from: Path) -> None:
    """A ``module:EnvId`` read from ``read_from`` may import its module only where the user allowed it."""
    module = env_id.rpartition(":")[0] if isinstance(env_id, str) else ""
    if module and not _import_allowed(module):
        raise BadRequest(f"{read_from} names the environment {env_id!r}, which imports the module {module!r}; a run "
                         f"folder alone never imports code: allow it with --allow-import {module} or "
                         f"{ALLOW_IMPORT_VARIABLE}={module} (when resuming, giving --env-id {env_id} again does too)")


def check_env_id(env_id: str, read_from: Optional[Path] = None) -> gym.envs.registration.EnvSpec:
    """The registered spec, or ValueError suggesting the closest registered ids.

    ``module:EnvId`` (gymnasium's own form, as ``gym.make`` takes it) imports ``module`` first, which
    registers the environment: how a custom environment is trained (see docs/ppo.md). ``read_from`` is the
    file the id was read from (a resumed, evaluated or tabulated run's): then the module is imported only
    where the user allowed it (``allow_import``, $NODE_RL_ALLOW_IMPORT, or imported already), because no
    file's content alone may run an installed module's import-time code."""
    if not isinstance(env_id, str) or not env_id:
        raise BadRequest(f"--env-id must be a Gymnasium environment id, got {env_id!r}")
    if read_from is not None:
        check_import_allowed(env_id, read_from)
    module, _, name = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except Exception as error:  # ImportError, or the module's own failure while registering
            raise BadRequest(f"--env-id {env_id}: cannot import {module!r} to register {name!r}: "
                             f"{type(error).__name__}: {error}") from None
    try:
        return gym.spec(name)
    except gym.error.Error:
        close = difflib.get_close_matches(name, list(gym.envs.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        where = f" (after importing {module!r}, which did not register it)" if module else ""
        raise BadRequest(f"unknown environment id {name!r}{where}{hint}") from None


def default_preset(env_id: str) -> str:
    entry_point = check_env_id(env_id).entry_point
    return "mujoco" if isinstance(entry_point, str) and entry_point.startswith(MUJOCO_ENTRY_POINT) else "classic"


class EpisodeReplay(gym.Wrapper):
    """Remembers how the current episode began and the actions since, so it can be replayed.

    The actions of one episode are kept, so an environment without a time limit makes the
    checkpoint grow with its episode (``--max-episode-steps`` bounds it)."""

    def __init__(self, env: gym.Env, index: int):
        super().__init__(env)
        self.index = index  # this env's place in the vector (restore_replay gets all of them)
        self._start: Optional[dict] = None
        self._actions: list = []

    def reset(self, *, seed=None, options=None):
        rng_state = None if seed is not None else copy.deepcopy(self.env.unwrapped.np_random.bit_generator.state)
        self._start = {"seed": seed, "options": copy.deepcopy(options), "rng_state": rng_state}
        self._actions = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self._actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def replay_state(self) -> dict:
        return {"start": copy.deepcopy(self._start), "actions": list(self._actions)}

    def restore_replay(self, states: list) -> np.ndarray:
        """Rebuilds the state recorded in ``states[self.index]``; returns the observation it ends on."""
        state = states[self.index]
        start = state["start"]
        if start["rng_state"] is not None:
            self.env.unwrapped.np_random.bit_generator.state = copy.deepcopy(start["rng_state"])
        obs, _ = self.reset(seed=start["seed"], options=start["options"])  # records the same start again
        for action in state["actions"]:  # tensors in the checkpoint: the env gets the array it got before
            obs, *_ = self.step(np.asarray(action))
        return obs


def _flat_observations(env: gym.Env) -> gym.Env:
    space = env.observation_space
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return env
    return gym.wrappers.FlattenObservation(env)  # the layout adapters.spaces describes


def _make(env_id: str, max_episode_steps: Optional[int], render_mode: Optional[str] = None) -> gym.Env:
    drop_model_file_notices()  # in this process, whichever makes the env (a vector env's worker too)
    # render_mode goes to the constructor only when asked for: many custom envs take no such argument.
    extra = {} if render_mode is None else {"render_mode": render_mode}
    try:
        return gym.make(env_id, max_episode_steps=max_episode_steps, **extra)
    except TypeError as error:
        if render_mode is not None and "render_mode" in str(error):
            raise BadRequest(f"{env_id} cannot render: its constructor takes no render_mode argument "
                             "(needed for --video)") from None
        raise


def make_env(env_id: str, max_episode_steps: Optional[int] = None, render_mode: Optional[str] = None) -> gym.Env:
    """One environment with flat observations (``max_episode_steps`` None keeps the registered limit)."""
    return _flat_observations(_make(env_id, max_episode_steps, render_mode))


def _maker(env_id: str, index: int, max_episode_steps: Optional[int], in_subprocess: bool):
    def make():
        if in_subprocess:
            ignore_interrupts_in_worker()
        return EpisodeReplay(make_env(env_id, max_episode_steps), index)
    return make


class FinalObsSyncVectorEnv(SyncVectorEnv):
    """Gymnasium's ``SyncVectorEnv`` with same-step autoreset whose ``info`` holds only what an episode's end
    leaves (``final_obs``, ``final_info`` and their masks), which is all PPO reads. The parent batches every
    key of every step's info into arrays (MuJoCo tasks report five or more each step): that costs about a
    tenth of a HalfCheetah step, every step, for numbers nobody reads. Everything else is the parent's."""

    def __init__(self, env_fns, **kwargs):
        super().__init__(env_fns, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)

    def step(self, actions):
        infos = {}
        for i, (action, env) in enumerate(zip(iterate(self.action_space, actions), self.envs, strict=True)):
            (self._env_obs[i], self._rewards[i], self._terminations[i], self._truncations[i],
             env_info) = env.step(action)
            if self._terminations[i] or self._truncations[i]:
                infos = self._add_info(infos, {"final_obs": self._env_obs[i], "final_info": env_info}, i)
                self._env_obs[i], _ = env.reset()
        self._observations = concatenate(self.single_observation_space, self._env_obs, self._observations)
        self._autoreset_envs = np.logical_or(self._terminations, self._truncations)
        return (copy.deepcopy(self._observations) if self.copy else self._observations, np.copy(self._rewards),
                np.copy(self._terminations), np.copy(self._truncations), infos)


def make_vector_env(env_id: str, num_envs: int, mode: str = "sync",
                    max_episode_steps: Optional[int] = None) -> gym.vector.VectorEnv:
    makers = [_maker(env_id, i, max_episode_steps, in_subprocess=mode == "async") for i in range(num_envs)]
    if mode == "async":
        return AsyncVectorEnv(makers, autoreset_mode=AutoresetMode.SAME_STEP)
    return FinalObsSyncVectorEnv(makers)


def spaces_of(env_id: str, max_episode_steps: Optional[int] = None) -> tuple[spaces.Space, spaces.Space]:
    """The raw observation and action spaces of one instance (made and closed); ValueError when the
    environment is registered but cannot be made here (a missing dependency, say)."""
    try:
        env = _make(env_id, max_episode_steps)  # as training makes it, so what passes here trains
    except Exception as error:  # gymnasium.error.DependencyNotInstalled, ImportError, the env's own errors
        raise BadRequest(f"cannot make environment {env_id!r}: {type(error).__name__}: {error}") from None
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


# MuJoCo's compiler prints one deprecation notice about HalfCheetah's own model file on every env creation.
#
# ``WARNING: compiler attribute 'settotalmass' is deprecated ...`` comes from gymnasium's
# ``half_cheetah.xml``, not from anything a user wrote or can change, and a training run
# makes envs many times (every env, every evaluation). MuJoCo's warning hook lets exactly
# that message be dropped; every other MuJoCo warning is printed as MuJoCo prints it.
# The start of the one message dropped (MuJoCo 3.3+ with gymnasium's HalfCheetah model).
DROPPED = ("compiler attribute 'settotalmass' is deprecated",)
_installed = False


def _print_unless_dropped(message: str) -> None:
    if not message.startswith(DROPPED):
        sys.stderr.write(f"WARNING: {message}\n")
        sys.stderr.flush()


def drop_model_file_notices() -> None:
    """Installs the filter once per process, unless MuJoCo is absent or someone installed a hook of their own."""
    global _installed
    if _installed:
        return
    _installed = True
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_print_unless_dropped)
