"""A Stable-Baselines3 features extractor made of a ``LatentODEBlock``.

    from stable_baselines3 import PPO
    from node_rl.adapters.sb3 import LatentODEExtractor

    PPO("MlpPolicy", env, policy_kwargs=dict(features_extractor_class=LatentODEExtractor,
                                             features_extractor_kwargs=dict(method="rk4")))

Observations arrive preprocessed by SB3 (one-hot Discrete, and so on) and are
flattened; the block decodes them to ``features_dim`` features for SB3's heads.
"""

from __future__ import annotations

from typing import Optional

try:
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
except ImportError as error:  # pragma: no cover - exercised without the extra installed
    raise ImportError("node_rl.adapters.sb3 needs Stable-Baselines3: pip install 'node-rl[sb3]'") from error

import torch
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim

from ..latent import LatentODEBlock


class LatentODEExtractor(BaseFeaturesExtractor):
    """SB3 features extractor: flatten -> ``LatentODEBlock`` -> ``features_dim`` features.

    Keyword arguments other than ``features_dim`` go to ``LatentODEBlock``
    (``latent_dim``, ``hidden``, ``method``, ``steps``, ``t1``, ``adjoint``, ``rtol``, ``atol``).
    """

    def __init__(self, observation_space: spaces.Space, features_dim: int = 64, *, latent_dim: int = 16,
                 hidden: int = 64, method: str = "rk4", steps: Optional[int] = None, **block_kwargs):
        super().__init__(observation_space, features_dim)
        self.flatten = torch.nn.Flatten()
        self.block = LatentODEBlock(get_flattened_obs_dim(observation_space), features_dim, latent_dim=latent_dim,
                                    hidden=hidden, method=method, steps=steps, **block_kwargs)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.block(self.flatten(observations).float())
