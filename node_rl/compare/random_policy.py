"""A random policy's return on an environment: the floor of the min-max normalized scores.

rliable's aggregates need scores on one scale across environments; as in Agarwal et al. (2021)
each environment's return is mapped to (R - R_random) / (R_best - R_random). ``R_random`` is
measured here: uniform random actions from the action space, ``EPISODES`` seeded episodes of the
environment made as training makes it. The measurement is cached in ``random_policy.json`` of the
comparison's output folder, keyed by what it depends on: the environment id and episode limit, the
episodes, the seed and this measurement's own version, and the versions of Gymnasium and of the
simulator (MuJoCo, Box2D) the environment runs on. Change any and it is measured again. (A custom
``module:EnvId`` environment's own code is not in the key: delete the file after changing it.)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.checkpoint import is_json_number, write_json
from ..ppo.run_files import read_json_object
from ..ppo.outcomes import BadRequest

EPISODES = 100
SEED = 0
METHOD = 1  # raise when measure() changes what it measures: every cached value is then measured again
CACHE = "random_policy.json"
SIMULATORS = {"gymnasium.envs.mujoco": "mujoco", "gymnasium.envs.box2d": "Box2D"}  # entry point -> package


def measure(env_id: str, max_episode_steps: Optional[int], episodes: int = EPISODES, seed: int = SEED) -> list[float]:
    """The returns of ``episodes`` episodes of uniformly random actions, seeded (the same every call)."""
    from ..ppo.envs import make_env
    env = make_env(env_id, max_episode_steps)
    env.action_space.seed(seed)
    returns = []
    try:
        for episode in range(episodes):
            env.reset(seed=seed + episode)
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                total, done = total + float(reward), terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


def simulator_version(env_id: str) -> Optional[str]:
    """The version of the physics package the environment's entry point runs on, if it is one we know."""
    import importlib.metadata

    from ..ppo.envs import check_env_id
    entry_point = check_env_id(env_id).entry_point
    for prefix, package in SIMULATORS.items():
        if isinstance(entry_point, str) and entry_point.startswith(prefix):
            try:
                return f"{package} {importlib.metadata.version(package.lower())}"
            except importlib.metadata.PackageNotFoundError:
                return None
    return None


def cache_key(env_id: str, max_episode_steps: Optional[int]) -> dict:
    import gymnasium
    return {"env_id": env_id, "max_episode_steps": max_episode_steps, "episodes": EPISODES, "seed": SEED,
            "method": METHOD, "gymnasium": gymnasium.__version__, "simulator": simulator_version(env_id)}


def _cached_entries(path: Path) -> list:
    try:
        entries = read_json_object(path).get("measurements", [])
    except BadRequest:  # none yet, or unreadable: measured again
        return []
    return entries if isinstance(entries, list) else []


def random_return(env_id: str, max_episode_steps: Optional[int], out: Path) -> float:
    """The mean return of the random policy, from ``out/random_policy.json`` when it holds a measurement with
    the same key, else measured now and cached there (a folder that cannot be written only loses the cache)."""
    path = Path(out) / CACHE
    key = cache_key(env_id, max_episode_steps)
    entries = [e for e in _cached_entries(path) if isinstance(e, dict)]
    for entry in entries:
        mean_return = entry.get("mean_return")
        if {name: entry.get(name) for name in key} == key and is_json_number(mean_return) and math.isfinite(
                mean_return):
            return float(mean_return)
    try:
        returns = measure(env_id, max_episode_steps)
    except BadRequest:
        raise
    except Exception as error:  # gymnasium's, or a simulator's (not installed, cannot start): one line, no traceback
        raise BadRequest(f"cannot measure a random policy's return on {env_id} (the floor of the normalized "
                         f"scores): {type(error).__name__}: {' '.join(str(error).split())}") from None
    entry = {**key, "mean_return": float(np.mean(returns)), "returns": returns}
    others = [e for e in entries if (e.get("env_id"), e.get("max_episode_steps")) != (env_id, max_episode_steps)]
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json(path, {"measurements": others + [entry]})
    except OSError:
        pass
    return entry["mean_return"]
