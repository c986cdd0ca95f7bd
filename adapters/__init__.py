"""node_rl.adapters: Gymnasium spaces to actor-critic networks, and glue to other RL libraries.

    >>> from node_rl.adapters import ActorCritic
    >>> net = ActorCritic.from_spaces(env.observation_space, env.action_space, torso="node", method="rk4")

``node_rl.adapters.sb3`` (optional, ``pip install 'node-rl[sb3]'``) holds a
Stable-Baselines3 features extractor built on ``LatentODEBlock``.
"""

from .actor_critic import TORSOS, ActorCritic
from .distributions import ActionHead, action_head
from .spaces import SUPPORTED_ACTIONS, SUPPORTED_OBSERVATIONS, check_observation_space, observation_size

__all__ = ["ActionHead", "ActorCritic", "SUPPORTED_ACTIONS", "SUPPORTED_OBSERVATIONS", "TORSOS", "action_head",
           "check_observation_space", "observation_size"]
