"""The folder one run writes: TensorBoard events, config.json, checkpoint.pt, summary.json."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import secrets
import socket
import time
from pathlib import Path
from typing import Optional

from .checkpoint import CHECKPOINT, load_checkpoint, write_json
from .run_files import FileMissing, open_lock, opened, read_json_object
from .config import PPOConfig
from .outcomes import BadRequest
from .model_names import model_name
from .provenance import PROVENANCE_FILE

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None

EVENTS_PATTERN = "events.out.tfevents.*"  # TensorBoard's event files
LOCK_FILE = ".lock"  # held by the process training in the folder; names it (pid, host) for the refusal message


def default_run_dir(config: PPOConfig) -> Path:
    model = model_name(config.policy, config.solver)  # compare's name for the model: ppo, node-rk4 ...
    if config.exp_name is not None:  # CleanRL's runs/<env>__<exp_name>__<seed>__<time>
        model = config.exp_name
    name = f"{config.env_id}__{model}__{config.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    return Path("runs") / name.replace(":", "-")  # module:EnvId and torchode:tsit5 make valid names everywhere


class FolderInUse(BadRequest):
    """Another process holds the run folder's lock (it is training there)."""


class RunFolder:
    def __init__(self, path: Path):
        self.path = Path(path)

    @classmethod
    def claim_new(cls, base: Path) -> "RunFolder":
        """A folder named ``base`` (or ``base-2``, ``base-3``... when taken), created here, so that two runs
        started in the same second never share one."""
        try:
            base.parent.mkdir(parents=True, exist_ok=True)
            for suffix in range(1, 1000):
                path = base if suffix == 1 else base.with_name(f"{base.name}-{suffix}")
                try:
                    path.mkdir()
                    return cls(path)
                except FileExistsError:
                    continue
        except OSError as error:
            raise BadRequest(f"cannot make a run folder in {base.parent}: {error.strerror or error}; "
                             "choose one with --run-dir") from None
        raise BadRequest(f"could not find a free run folder next to {base}")

    @contextlib.contextmanager
    def locked(self):
        """Holds an advisory lock on the folder while training in it: a second process that would train in
        the same folder (two resumes, two grids) is refused instead of interleaving checkpoints. The kernel
        drops the lock when the process ends, however it ends (kill -9 included)."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise BadRequest(f"cannot write the run folder {self.path}: {error.strerror or error}") from None
        handle = open_lock(self.path / LOCK_FILE)  # never through a link: the holder's note is written into it
        try:
            self._take(handle, fcntl.LOCK_EX if fcntl is not None else 0)
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            handle.flush()
            yield self
        finally:
            handle.close()  # releases the lock

    def _take(self, handle, mode: int) -> None:
        """flock ``mode`` on the open lock file, without waiting: FolderInUse, naming the holder, when held."""
        if fcntl is None:  # Windows: there, nothing stops a second process
            return
        try:
            fcntl.flock(handle, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            note = handle.read(200)
            holder = (note.decode(errors="replace") if isinstance(note, bytes) else note).strip() or "another process"
            raise FolderInUse(f"{self.path} is in use by another training process ({holder}); wait for it "
                              "to end, or stop it, before training in this folder") from None

    def check_not_in_use(self) -> None:
        """Refuses a folder another process is training in, without writing anything: a shared lock on the
        existing lock file, opened read-only (no lock file, no one training), released at once. Checked before
        the request's other checks, so that a busy folder is named as such; ``locked`` holds the lock itself."""
        try:
            with opened(self.path / LOCK_FILE, 4096) as handle:
                self._take(handle, fcntl.LOCK_SH if fcntl is not None else 0)
        except FileMissing:
            return
        except FolderInUse:
            raise
        except BadRequest:  # a link or a FIFO at .lock: ``locked`` refuses it when this run comes to write
            return

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def config_file(self) -> Path:
        return self.path / "config.json"

    @property
    def summary_file(self) -> Path:
        return self.path / "summary.json"

    def check_holds_no_run(self) -> None:
        """Refuses a folder holding a run's checkpoint (or anything at its name): nothing gets overwritten. A
        folder whose run failed before its first checkpoint can be reused."""
        self.check_not_in_use()
        self._refuse_a_checkpoint()

    def _refuse_a_checkpoint(self) -> None:
        if os.path.lexists(self.checkpoint):
            raise BadRequest(f"{self.path} already holds a run; continue it with --resume {self.path} "
                             "or choose another --run-dir")

    def create(self, config: PPOConfig) -> None:
        """Writes a new run's config in the folder this process holds (checked again under the lock: another
        process may have started a run here since)."""
        self._refuse_a_checkpoint()
        try:
            self._forget_failed_run()
            self.write_config(config)
        except OSError as error:
            raise BadRequest(f"cannot write the run folder {self.path}: {error.strerror or error}") from None

    def event_files(self) -> list[Path]:
        return sorted(self.path.glob(EVENTS_PATTERN))

    def _forget_failed_run(self) -> None:
        """A run that stopped before its first checkpoint leaves events and a summary; a new run in the folder
        replaces them, or its curves and table would mix the two."""
        for stale in (*self.event_files(), self.summary_file, self.path / "evaluation.json",
                      self.path / PROVENANCE_FILE):
            stale.unlink(missing_ok=True)

    def write_config(self, config: PPOConfig) -> None:
        """config.json is the one record of a run's settings (a resume that extends the budget rewrites it)."""
        write_json(self.config_file, dataclasses.asdict(config))

    def saved_config(self) -> dict:
        """config.json's settings as a dict, checked (``PPOConfig.from_saved``)."""
        return dataclasses.asdict(self.saved_run_config())

    def saved_run_config(self) -> PPOConfig:
        if not self.path.exists():
            raise BadRequest(f"{self.path} does not exist")
        if not self.path.is_dir():
            raise BadRequest(f"{self.path} is a file, not a run folder")
        try:
            saved = read_json_object(self.config_file)
        except FileMissing:
            raise BadRequest(f"{self.path} is not a run folder (no config.json)") from None
        return PPOConfig.from_saved(saved, str(self.config_file))

    def load_checkpoint(self) -> dict:
        return load_checkpoint(self.checkpoint)

    def load_checkpoint_as_read(self) -> tuple[dict, tuple]:
        """The checkpoint's state, and the file's identity when it was read (``check_checkpoint_unchanged``)."""
        before = self._checkpoint_identity()
        return self.load_checkpoint(), before

    def _checkpoint_identity(self) -> Optional[tuple]:
        try:
            found = os.lstat(self.checkpoint)
        except OSError:
            return None
        return found.st_dev, found.st_ino, found.st_size, found.st_mtime_ns  # a new checkpoint is a new inode

    def check_checkpoint_unchanged(self, identity: tuple) -> None:
        """Refuses to go on from a checkpoint that another process replaced after this one read it (a resume
        reads and checks before it takes the lock, so that a refusal writes nothing)."""
        if self._checkpoint_identity() != identity:
            raise FolderInUse(f"{self.checkpoint} changed while this resume was starting: another process trained "
                              "in this folder; resume again to continue from its checkpoint")

    def write_summary(self, summary: dict) -> None:
        write_json(self.summary_file, summary)

    def writer(self, purge_step: Optional[int] = None):
        # Imported here: TensorBoard's import is slow and only training needs it.
        from torch.utils.tensorboard import SummaryWriter
        # purge_step hides events a previous session logged at or after that step.
        # A random suffix: TensorBoard opens its file by a name made of the time, host and pid, through any link
        # planted there; a name no one can guess cannot have been planted.
        return SummaryWriter(log_dir=str(self.path), purge_step=purge_step, filename_suffix=f".{secrets.token_hex(8)}")
