"""Which Gymnasium observation spaces the actor-critic takes, and how big a flat row is.

Observations reach the networks flattened exactly as ``gymnasium.spaces.flatten``
lays them out (the environment side wraps envs in ``FlattenObservation``): a Box
of any shape becomes its values, Discrete a one-hot row, MultiDiscrete one one-hot
block per entry, MultiBinary its bits, and Dict/Tuple the concatenation of their
parts. The networks take float batches of shape ``(B, flatdim(space))``.
"""

from __future__ import annotations

from gymnasium import spaces

SUPPORTED_OBSERVATIONS = "Box, Discrete, MultiDiscrete, MultiBinary, and Dict or Tuple of those"
SUPPORTED_ACTIONS = "Discrete, Box, MultiDiscrete, MultiBinary"


def check_observation_space(space: spaces.Space) -> None:
    """ValueError naming the offending (sub)space when ``space`` cannot be flattened to a fixed-size row."""
    if isinstance(space, (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)):
        return
    if isinstance(space, spaces.Dict):
        for part in space.spaces.values():
            check_observation_space(part)
        return
    if isinstance(space, spaces.Tuple):
        for part in space.spaces:
            check_observation_space(part)
        return
    raise ValueError(f"unsupported observation space {space!r} ({type(space).__name__}); "
                     f"supported: {SUPPORTED_OBSERVATIONS}")


def observation_size(space: spaces.Space) -> int:
    """Length of one flattened observation row."""
    check_observation_space(space)
    return int(spaces.flatdim(space))
