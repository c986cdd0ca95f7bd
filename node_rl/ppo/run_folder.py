"""The folder one run writes: TensorBoard events, config.json, checkpoint.pt, summary.json."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

from .checkpoint import CHECKPOINT, write_json
from .config import PPOConfig


def default_run_dir(config: PPOConfig) -> Path:
    model = config.policy if config.policy == "mlp" else f"node-{config.solver.replace(':', '-')}"
    return Path("runs") / f"{config.env_id}__{model}__{config.seed}__{time.strftime('%Y%m%d-%H%M%S')}"


class RunFolder:
    def __init__(self, path: Path):
        self.path = Path(path)

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def config_file(self) -> Path:
        return self.path / "config.json"

    @property
    def summary_file(self) -> Path:
        return self.path / "summary.json"

    def create(self, config: PPOConfig) -> None:
        """Makes the folder for a new run; refuses one that holds a run's checkpoint (nothing gets overwritten).

        A folder whose run failed before its first checkpoint can be reused."""
        if self.checkpoint.exists():
            raise ValueError(f"{self.path} already holds a run; continue it with --resume {self.path} "
                             "or choose another --run-dir")
        self.path.mkdir(parents=True, exist_ok=True)
        write_json(self.config_file, dataclasses.asdict(config))

    def saved_config(self) -> dict:
        if not self.config_file.is_file():
            raise ValueError(f"{self.path} is not a run folder (no config.json)")
        return json.loads(self.config_file.read_text())

    def write_summary(self, summary: dict) -> None:
        write_json(self.summary_file, summary)

    def writer(self, purge_step: Optional[int] = None):
        # Imported here: TensorBoard's import is slow and only training needs it.
        from torch.utils.tensorboard import SummaryWriter
        # purge_step hides events a previous session logged past the checkpoint it resumes from.
        return SummaryWriter(log_dir=str(self.path), purge_step=purge_step)
