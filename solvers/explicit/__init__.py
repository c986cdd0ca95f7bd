"""Explicit Runge-Kutta: the in-house fixed-grid stepper (``runge_kutta``) and the Butcher tableaux it
runs (``tableaux``): euler, midpoint, rk4 and the tableaux a user registers."""
