"""What a comparison reads from one finished run folder."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from ..ppo.errors import BadRequest
from .models import model_of

EVALUATION_EPISODES = 10


@dataclass(frozen=True)
class RunRecord:
    path: Path
    env_id: str
    model: str
    seed: int
    steps: int
    final_return: float  # mean of the last 100 training episodes (summary.json)
    final_ep_len: float
    elapsed_s: float
    eval_return: float  # deterministic, 10 episodes, with the run's saved normalization


def checkpoint_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    try:
        with Path(path).open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    except FileNotFoundError:
        raise BadRequest(f"{path} is missing: the run has no policy to evaluate (--no-eval skips evaluation)") from None
    except OSError as error:
        raise BadRequest(f"cannot read {path}: {error.strerror or error}") from None
    return digest.hexdigest()


def _cached_evaluation(path: Path) -> dict:
    try:
        cached = json.loads(path.read_bytes())
    except (OSError, ValueError):  # none yet, or unreadable: evaluate again
        return {}
    return cached if isinstance(cached, dict) else {}


def _evaluation(folder: Path, steps: int) -> dict:
    """Deterministic evaluation of the run's policy, cached in the folder (evaluation.json).

    The cache is keyed to the checkpoint it evaluated (its sha256) and the run's step count:
    a run extended or retrained since is evaluated again, and the cache rewritten."""
    from ..evaluate import evaluate
    from ..ppo.checkpoint import CHECKPOINT, write_json
    cache = folder / "evaluation.json"
    sha256 = checkpoint_sha256(folder / CHECKPOINT)
    cached = _cached_evaluation(cache)
    mean = cached.get("mean_return")
    if (cached.get("checkpoint_sha256") == sha256 and cached.get("steps") == steps
            and isinstance(mean, (int, float)) and not isinstance(mean, bool)):
        return cached
    result = {**evaluate(str(folder), episodes=EVALUATION_EPISODES, deterministic=True),
              "checkpoint_sha256": sha256, "steps": steps}
    try:
        write_json(cache, result)
    except OSError:  # a read-only folder: the evaluation is still used, only not cached
        pass
    return result


def read_run(folder: Path, evaluate: bool = True) -> RunRecord:
    folder = Path(folder)
    try:
        config = json.loads((folder / "config.json").read_text())
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise BadRequest(f"{folder} is not a finished run folder: {error}") from None
    if summary.get("status") != "finished":
        raise BadRequest(f"{folder} has not finished (status {summary.get('status')!r}); resume it first")
    eval_return = _evaluation(folder, summary["total_timesteps"])["mean_return"] if evaluate else float("nan")
    return RunRecord(path=folder, env_id=summary["env_id"], model=model_of(config), seed=summary["seed"],
                     steps=summary["total_timesteps"], final_return=_number(summary["final_return"]),
                     final_ep_len=_number(summary["final_ep_len"]), elapsed_s=summary["elapsed_s"],
                     eval_return=eval_return)


def _number(value) -> float:
    return float("nan") if value is None else float(value)  # summary.json writes "no episode yet" as null


def find_runs(roots) -> list[Path]:
    """Every run folder (one holding summary.json and config.json) under the given folders."""
    found = []
    for root in roots:
        root = Path(root)
        if not root.exists():
            raise BadRequest(f"no such folder: {root}")
        if (root / "summary.json").is_file():
            candidates = [root]
        else:
            candidates = sorted(p.parent for p in root.rglob("summary.json"))
        found.extend(p for p in candidates if (p / "config.json").is_file())
    if not found:
        raise BadRequest(f"no run folders (with summary.json and config.json) under {', '.join(map(str, roots))}")
    return found
