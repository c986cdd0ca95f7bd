"""Other libraries' integrators behind the registry, results unchanged: torchdiffeq (every method, as
``torchdiffeq:<name>``), torchode (per-sample dopri5/tsit5) and scipy's solve_ivp (BDF, Radau, LSODA)."""
