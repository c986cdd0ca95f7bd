"""What a comparison reads from one finished run folder."""

from __future__ import annotations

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


def _evaluation(folder: Path) -> dict:
    """Deterministic evaluation of the run's policy, cached in the folder (evaluation.json)."""
    cached = folder / "evaluation.json"
    if cached.is_file():
        return json.loads(cached.read_text())
    from ..evaluate import evaluate
    from ..ppo.checkpoint import write_json
    result = evaluate(str(folder), episodes=EVALUATION_EPISODES, deterministic=True)
    write_json(cached, result)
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
    eval_return = _evaluation(folder)["mean_return"] if evaluate else float("nan")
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
