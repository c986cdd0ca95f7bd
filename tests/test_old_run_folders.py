"""Run folders written by earlier versions still evaluate: results/table1's runs were trained before
--compile and compare's variants existed, so their config.json lacks those fields, which read with the
defaults those runs ran with (PPOConfig.from_saved)."""

import json
import shutil
from pathlib import Path

import pytest

from node_rl.evaluate import evaluate
from node_rl.ppo.config import ADDED_SPEED_FIELDS

REPO = Path(__file__).resolve().parents[1]
OLD_RUNS = ["Acrobot-v1/node-rk4/seed-1", "Acrobot-v1/ppo/seed-1", "Acrobot-v1/node-dopri5/seed-1"]


@pytest.mark.parametrize("run", OLD_RUNS)
def test_an_old_table1_run_evaluates_to_its_recorded_returns(run, tmp_path):
    source = REPO / "results" / "table1" / run
    saved = json.loads((source / "config.json").read_text())
    assert not set(ADDED_SPEED_FIELDS) & set(saved)  # an old folder indeed: what this test is about
    copy = tmp_path / "run"
    shutil.copytree(source, copy)  # evaluate only reads, but the committed folder stays out of harm's way
    got = evaluate(str(copy), episodes=3, warn_if_elsewhere=False)
    recorded = json.loads((source / "evaluation.json").read_text())
    # Deterministic actions (an argmax over Acrobot's three) and integer returns: the recorded episodes again.
    assert got["returns"] == recorded["returns"][:3]
    assert got["lengths"] == recorded["lengths"][:3]
