"""``--track``: a run's TensorBoard scalars and config mirrored to Weights & Biases, as CleanRL's ``--track`` does.

wandb is an optional extra (``pip install 'node-rl[wandb]'``), imported only by a tracked run. The
session's SummaryWriter is wrapped (``MirroredWriter``): each scalar it writes to TensorBoard goes to
the W&B run in the same call, at the same step, so the two logs hold the same values.

Each training session is a W&B run of its own, named after the run folder and grouped under
``exp_name`` (or, without one, the folder's name): a resumed run starts a new W&B run in the same
group whose charts go on from the checkpoint's step. (Reusing one W&B run would keep, beside the
resumed curve, what the stopped session logged after its checkpoint, which TensorBoard's purge hides.)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .config import PPOConfig
from .outcomes import BadRequest, RunStatus
from ..dataclass_cli import flag
from .wording import it_or_them, only_apply

INSTALL = "pip install 'node-rl[wandb]'"
# The settings that only a tracked run reads (exp_name also names the default run folder).
TRACKING_ONLY = ("wandb_project", "wandb_entity")
EXIT_CODES = {RunStatus.FINISHED: 0, RunStatus.INTERRUPTED: 130}  # else 1


def _import_wandb():
    try:
        import wandb
    except ImportError as error:
        broken = "" if error.name == "wandb" else f" (importing it failed: {error})"
        raise BadRequest(f"--track logs to Weights & Biases, which needs wandb{broken}: {INSTALL}, "
                         "or train without --track") from None
    return wandb


def _check_name(flag: str, value) -> None:
    if not isinstance(value, str) or not value.strip():
        raise BadRequest(f"{flag} must be a non-empty name; got {value!r}")


def check_tracking(config: PPOConfig, explicit) -> None:
    """BadRequest for a tracking request that cannot be met or that this run would ignore, before training."""
    if config.exp_name is not None:
        _check_name("--exp-name", config.exp_name)
        if any(bad in config.exp_name for bad in ("/", "\\", "\0")) or config.exp_name in (".", ".."):
            raise BadRequest(f"--exp-name names the run folder, so it cannot hold a path; got {config.exp_name!r}")
    if not config.track:
        ignored = [name for name in TRACKING_ONLY if name in explicit]
        if config.exp_name is not None and config.run_dir is not None and "exp_name" in explicit:
            ignored.append("exp_name")  # it names neither the folder (--run-dir does) nor a W&B run
        if ignored and not config.resume:  # a resume without --track may stop tracking a tracked run
            raise BadRequest(f"{only_apply(map(flag, ignored))} with --track (logging to Weights & Biases), "
                             f"which is off; add --track or drop {it_or_them(ignored)}")
        return
    _check_name("--wandb-project", config.wandb_project)
    if config.wandb_entity is not None:
        _check_name("--wandb-entity", config.wandb_entity)
    _import_wandb()


class Tracker:
    """The W&B run of one training session, or nothing when the run is not tracked."""

    def __init__(self, run=None):
        self._run = run

    @classmethod
    def start(cls, config: PPOConfig, folder: Path) -> "Tracker":
        if not config.track:
            return cls()
        wandb = _import_wandb()
        try:
            run = wandb.init(project=config.wandb_project, entity=config.wandb_entity, name=folder.name,
                             group=config.exp_name or folder.name, config=dataclasses.asdict(config))
        except wandb.errors.Error as error:  # not logged in, no network, a project one may not write to...
            cause = " ".join(str(error).split())
            raise BadRequest(f"--track could not start a Weights & Biases run: {cause} (to log without an account "
                             "or a network: WANDB_MODE=offline, and `wandb sync` later)") from None
        # W&B's charts against the environment steps, as TensorBoard's, not against W&B's count of log calls.
        run.define_metric("global_step")
        run.define_metric("*", step_metric="global_step")
        return cls(run)

    def mirror(self, writer):
        """``writer`` (the session's SummaryWriter), or, for a tracked run, it with every scalar also sent."""
        return writer if self._run is None else MirroredWriter(writer, self._run)

    def finish(self, status: str) -> None:
        """Ends the W&B run with the command line's exit status: 0 finished, 130 interrupted (resumable),
        1 diverged or failed (W&B marks every non-zero one failed, and shows the code)."""
        if self._run is not None:
            run, self._run = self._run, None
            run.finish(exit_code=EXIT_CODES.get(status, 1))


class MirroredWriter:
    """A SummaryWriter whose scalars also go to a W&B run, at the same step.

    Not wandb's TensorBoard sync (``sync_tensorboard=True``, CleanRL's way): with wandb 0.32 it also sent a
    resumed session's W&B run the earlier session's event file when the resume began within the same second,
    and without a root folder patched in it waits 10 s at the end. Sending each scalar where it is written
    has neither problem."""

    def __init__(self, writer, run):
        self._writer, self._run = writer, run

    def add_scalar(self, tag: str, value, global_step: int) -> None:
        self._writer.add_scalar(tag, value, global_step)
        self._run.log({tag: value, "global_step": global_step})

    def close(self) -> None:
        self._writer.close()
