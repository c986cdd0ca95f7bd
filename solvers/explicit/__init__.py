"""Explicit Runge-Kutta: the in-house fixed-grid stepper (``runge_kutta``) and the Butcher tableaux it runs
(``tableaux``: euler, midpoint, rk4 and the tableaux a user registers); the adaptive stepper (``adaptive_rk``),
its embedded pairs (``embedded_tableaux``: dopri5, bosh3, tsit5) and torchdiffeq's step-size control
(``step_control``)."""
