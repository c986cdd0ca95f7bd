"""``node_rl.odeint``: torchdiffeq 0.2.5's call served by the registry (``odeint``), with the fixed
grids of its step_size and grid_constructor options (``grid``)."""
