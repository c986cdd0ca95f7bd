"""The two ways a run ends early: a request that cannot be trained, or training that cannot go on."""


class BadRequest(ValueError):
    """The request cannot be trained (unknown env, bad sizes, unusable folder...); nothing was started.
    The command line prints it as one line and exits with status 2."""


class TrainingStopped(RuntimeError):
    """Training could not go on (a non-finite loss, gradient or ODE state); the last good checkpoint is kept.
    The command line exits with status 1."""
