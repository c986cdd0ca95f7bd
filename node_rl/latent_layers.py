"""A forwarding name: blocks pickled by node-rl 0.1.0 name their layers' classes in ``node_rl.latent_layers``;
they now live in ``node_rl.latent.layers`` (tests/test_latent_block.py loads such a pickle)."""

from .latent.layers import LinearTanh, TimeDependentField  # noqa: F401
