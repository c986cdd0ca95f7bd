"""Learning, not just running: PPO and NODE-PPO solve Acrobot-v1 at the default config (slow: select with -m slow)."""

import pytest

from node_rl.ppo import PAPER_BUDGETS, PPOConfig, train


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["mlp", "node"])
def test_acrobot_is_solved_within_the_paper_budget(tmp_path, policy):
    summary = train(PPOConfig(policy=policy, progress=False, run_dir=str(tmp_path / "run")))
    print(f"Acrobot-v1 {policy}: final_return {summary['final_return']:.1f} after {summary['total_timesteps']} "
          f"steps in {summary['elapsed_s']:.1f} s")
    assert summary["status"] == "finished"
    assert summary["solver"] == ("rk4" if policy == "node" else None)
    assert summary["total_timesteps"] == PAPER_BUDGETS["Acrobot-v1"] == 100_352
    assert summary["final_return"] >= -100
