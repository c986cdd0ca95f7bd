"""A forwarding name: blocks pickled by node-rl 0.1.0 (``torch.save(block)``) name ``node_rl.latent_ode``;
the block now lives in ``node_rl.latent`` (tests/test_latent_block.py loads such a pickle)."""

from .latent.block import LatentODEBlock  # noqa: F401
