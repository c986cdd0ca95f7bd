"""A random policy's return on an environment: the floor of the min-max normalized scores.

rliable's aggregates need scores on one scale across environments; as in Agarwal et al. (2021)
each environment's return is mapped to (R - R_random) / (R_best - R_random). ``R_random`` is
measured here: uniform random actions from the action space, ``EPISODES`` seeded episodes of the
environment made as training makes it. The measurement is cached in ``random_policy.json`` of the
comparison's output folder, keyed by everything it depends on (environment id, episode limit,
episodes, seed, Gymnasium's version): change any and it is measured again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.checkpoint import is_json_number, read_json_object, write_json
from ..ppo.errors import BadRequest

EPISODES = 100
SEED = 0
CACHE = "random_policy.json"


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


def cache_key(env_id: str, max_episode_steps: Optional[int]) -> dict:
    import gymnasium
    return {"env_id": env_id, "max_episode_steps": max_episode_steps, "episodes": EPISODES, "seed": SEED,
            "gymnasium": gymnasium.__version__}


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
        if {name: entry.get(name) for name in key} == key and is_json_number(entry.get("mean_return")):
            return float(entry["mean_return"])
    returns = measure(env_id, max_episode_steps)
    entry = {**key, "mean_return": float(np.mean(returns)), "returns": returns}
    others = [e for e in entries if (e.get("env_id"), e.get("max_episode_steps")) != (env_id, max_episode_steps)]
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json(path, {"measurements": others + [entry]})
    except OSError:
        pass
    return entry["mean_return"]
