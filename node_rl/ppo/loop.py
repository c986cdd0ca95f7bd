"""The PPO loop, top to bottom: collect -> GAE -> update -> log, then a checkpoint now and then.

Each step is one call into the module that holds it, as in CleanRL's single-file loop:

- ``rollout.py``: acting, stepping the environments, normalizing, bootstrapping truncations; the
  rollout buffer and its GAE advantages;
- ``update.py``: PPO's epochs of shuffled minibatches;
- ``session.py``: what a run holds (networks, environments, statistics, its log and checkpoint).

``run`` also says how each kind of stop is recorded: a Ctrl-C or ``stop_after_iterations`` ends
with a checkpoint, a diverged update keeps the last good one, and ``summary.json`` always agrees
with the checkpoint it sits beside.
"""

from __future__ import annotations

from typing import Optional

import torch

from ..solvers import SolverError
from .rollout import NonFiniteData
from .outcomes import RunStatus, TrainingStopped
from .interrupt import StopRequests
from .progress import Progress
from .session import TrainingCallback, TrainingSession
from .update import NonFiniteLoss, ppo_update


def iteration(session: TrainingSession) -> None:
    """One PPO iteration: a rollout, its advantages, the update, the log."""
    config, agent, buffer = session.config, session.agent, session.buffer
    if config.anneal_lr:  # over the run's current budget (extending a run stretches the schedule)
        session.learning_rate = config.learning_rate_at(session.iteration)

    rollout_nfe = session.collect_rollout()
    with torch.no_grad():
        last_value = agent.get_value(session.collector.obs)
    advantages, returns = buffer.advantages(last_value, config.gamma, config.gae_lambda)
    losses = ppo_update(agent, session.optimizer, *buffer.flat(), advantages.reshape(-1), returns.reshape(-1), config,
                        session.loss_of)

    session.finish_update(losses, rollout_nfe)


def run(session: TrainingSession, stop_after_iterations: Optional[int] = None,
        callback: Optional[TrainingCallback] = None) -> dict:
    """Trains to the budget, or until a stop request; returns the summary."""
    callback = callback or TrainingCallback()
    # The handlers stay installed to the end: a second Ctrl-C during the last summary.json waits for it too.
    with StopRequests() as stop:
        try:
            callback.on_training_start(session)
            _train(session, stop, stop_after_iterations, callback)
        except KeyboardInterrupt:  # the second Ctrl-C: the last checkpoint stays as it was
            session.end(RunStatus.INTERRUPTED)
            raise
        except (NonFiniteLoss, NonFiniteData, SolverError) as error:
            raise TrainingStopped(session.record_divergence(error)) from error
        except BaseException as error:
            session.end(RunStatus.FAILED, f"{type(error).__name__}: {error}")
            raise
        finally:
            with stop.writing():
                session.folder.write_summary(session.final_summary())
    return session.final_summary()


def _train(session: TrainingSession, stop: StopRequests, stop_after_iterations: Optional[int],
           callback: TrainingCallback) -> None:
    """The loop proper; sets the status of a run that finished or stopped on request."""
    config = session.config
    progress = Progress(config.steps_to_train, config.progress)
    while session.iteration < config.num_iterations:
        iteration(session)
        callback.on_update(session)
        last = session.iteration == config.num_iterations
        progress.update(session.global_step, session.episodes.mean_return, session.sps(), final=last)
        stopping = stop.requested or session.iteration == stop_after_iterations
        if last or stopping or session.iteration % config.checkpoint_every == 0:
            with stop.writing():  # torch.save cut short by a KeyboardInterrupt fails the run (interrupt.py)
                session.checkpoint()
            stopping = stopping or stop.requested  # a request during the write: the checkpoint is already current
        if stopping and not last:
            session.end(RunStatus.INTERRUPTED)
            return
    session.end(RunStatus.FINISHED)
