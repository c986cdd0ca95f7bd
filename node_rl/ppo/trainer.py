"""``train(config)``: checks the request, prepares the run folder, and runs the loop (``loop.py``) over a
``TrainingSession``.

A checkpoint (model, optimizer, normalization statistics, RNG states, environment
replay state, step count) is written every ``checkpoint_every`` updates and at the
end, so that ``--resume`` continues exactly where the run stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from pathlib import Path
from typing import Optional

import torch

from . import loop, provenance
from .run_files import read_json_object
from .checks import check_budget_covers, check_checkpoint_fits, checked, resolve_device
from .checkpoint_fields import check_resumable
from .config import PPOConfig, is_finished, nothing_to_train_notice, rounding_notice
from .outcomes import BadRequest, RunStatus, TrainingStopped, TrainingSummary
from .run_folder import RunFolder, default_run_dir
from .session import TrainingCallback, TrainingSession

__all__ = ["BadRequest", "TrainingCallback", "TrainingStopped", "train"]


def train(config: PPOConfig, *, stop_after_iterations: Optional[int] = None, explicit=None,
          callback: Optional[TrainingCallback] = None) -> TrainingSummary:
    """Trains as ``config`` says and returns the summary (also written to ``summary.json``).

    ``config.resume`` continues the run in that folder; build such a config with
    ``node_rl.ppo.resumed_config``. ``stop_after_iterations`` ends this session early,
    with a checkpoint, as an interruption would (the run can be resumed to its budget).
    ``explicit`` names the settings the user gave (the command line passes its flags); one that the
    run would ignore (``--solver`` with ``--policy mlp``, say) is refused. By default, the settings that
    differ from their defaults. ``callback`` (a ``TrainingCallback``) is called once the session is ready, just
    before its first update, and after each update (``node_rl.bench.ppo_breakdown`` times the session's parts
    this way).
    Raises ``BadRequest`` (a ValueError) before anything starts, and ``TrainingStopped``
    when training diverges.
    """
    if config.resume and (config.run_dir is None or Path(config.run_dir) != Path(config.resume)):
        raise BadRequest("a resumed run continues its own config and folder: build the config with "
                         "node_rl.ppo.resumed_config(run_dir, overrides)")
    if config.resume:
        folder = RunFolder(config.run_dir)
        folder.check_not_in_use()
        # The files first: an edited config.json is named as such, whatever it now says.
        state, read_as = folder.load_checkpoint_as_read()
        check_checkpoint_fits(config, state, folder)
        config, observation_space, action_space = checked(config, explicit)
        # Every field the session will load, before any is used (the budget checks below read the step count).
        check_resumable(state, folder.checkpoint, config, observation_space, action_space,
                        resolve_device(config.device))
        check_budget_covers(config, state)
        if is_finished(config, state):
            _say(nothing_to_train_notice(folder.path, config, state))
            saved = _summary_of(folder, state)
            if saved is not None:  # before the session: nothing written, no provenance segment, no events file
                return saved
            # summary.json is behind the checkpoint (a kill between the two writes): the session rewrites it
        else:
            _say(rounding_notice(config))
        return _train_in(folder, config, observation_space, action_space, (state, read_as), stop_after_iterations,
                         callback)
    config, observation_space, action_space = checked(config, explicit)
    _say(rounding_notice(config))
    if config.run_dir is not None:
        folder = RunFolder(config.run_dir)
        folder.check_holds_no_run()  # before anything is made
        return _train_in(folder, config, observation_space, action_space, None, stop_after_iterations, callback)
    folder = RunFolder.claim_new(default_run_dir(config))  # made now, so that two runs never share one
    try:
        return _train_in(folder, dataclasses.replace(config, run_dir=str(folder.path)), observation_space,
                         action_space, None, stop_after_iterations, callback)
    except BadRequest:  # refused before the first write (the W&B project, say): the claim is undone
        with contextlib.suppress(OSError):
            folder.path.rmdir()  # only if still empty
        raise


def _say(notice: Optional[str]) -> None:
    """A budget notice on stderr, where the progress line and the refusals go; None says nothing."""
    if notice is not None:
        sys.stderr.write(notice + "\n")


def _summary_of(folder: RunFolder, state: dict) -> Optional[dict]:
    """summary.json when it describes the finished checkpoint ``state``; else None."""
    try:
        saved = read_json_object(folder.summary_file)
    except BadRequest:
        return None
    current = (saved.get("status") == RunStatus.FINISHED and saved.get("total_timesteps") == state["global_step"]
               and saved.get("iterations") == state["iteration"])
    return saved if current else None


def _train_in(folder: RunFolder, config: PPOConfig, observation_space, action_space, resumed: Optional[tuple],
              stop_after_iterations: Optional[int], callback: Optional[TrainingCallback]) -> dict:
    """Runs a session in ``folder``; ``resumed`` is ``(checkpoint state, the file's identity when it was read)``
    for a resume (``RunFolder.load_checkpoint_as_read``).

    Whatever can refuse the request comes before the first write into the folder: the session is built and
    the checkpoint loaded into it in memory, and the W&B run started (a project it cannot log to is refused);
    only then is the folder made and locked, and provenance, config and the log written. So a refusal leaves
    the folder as it was (docs/ppo.md's bad-input table checks every one)."""
    device = resolve_device(config.device)
    torch.set_num_threads(config.torch_threads)
    state = None if resumed is None else resumed[0]
    if state is not None:
        provenance.warn_if_elsewhere(folder.path, device, "resuming")
    session = TrainingSession.prepared(config, device, folder, observation_space, action_space, state)
    try:
        with folder.locked():
            if resumed is None:
                folder.create(config)
            else:
                folder.check_checkpoint_unchanged(resumed[1])
                folder.write_config(config)  # a resume may extend the budget: config.json stays the one record
            segments = provenance.record_segment(folder.path, 0 if state is None else state["global_step"], device)
            session.open(provenance.ran_elsewhere(segments))
            return loop.run(session, stop_after_iterations, callback)
    finally:
        session.close()  # and finishes the W&B run
