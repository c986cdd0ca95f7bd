"""``python -m node_rl.ppo_bench``: training speed of our PPO against Stable-Baselines3, and NODE-PPO's overhead.

On HalfCheetah-v5 with CleanRL's MuJoCo hyperparameters (1 env, 2048 steps per
update, 10 epochs of 32 minibatches, observation normalization and reward
scaling), one CPU thread each, it trains in turn, for the same number of steps:

- our PPO with the MLP policy,
- Stable-Baselines3's PPO with the same settings and network (VecNormalize for the
  normalization; needs ``pip install 'node-rl[sb3]'``),
- our NODE-PPO (rk4, the default block).

The runs are interleaved over ``--rounds`` rounds and each ratio is the median of
the per-round ratios, so a slow spell on a shared machine hits all three. It prints

    SPS ours / SPS SB3            target >= 1.5
    delta_time NODE vs MLP        (T_node - T_mlp) / T_mlp, target <= 0.3

and exits 1 when a target is missed. Setup (building envs and networks) is not timed.

``--breakdown`` instead prints where one update's time goes and the floor under it, for mlp and
node-rk4 with 1 and 4 steps (``node_rl/ppo_breakdown.py``), with the target ours / floor <= 1.3
for mlp.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from .ppo import PPOConfig, train
from .ppo_breakdown import floor, median_parts, print_breakdown, trainer_breakdown

ENV_ID = "HalfCheetah-v5"
SPS_TARGET = 1.5
DELTA_TIME_TARGET = 0.3
FLOOR_TARGET = 1.3


def ours(policy: str, steps: int, folder: Path, ode_steps=None) -> float:
    """Seconds our PPO took to train ``steps`` steps (its own elapsed time, setup excluded)."""
    summary = train(PPOConfig(env_id=ENV_ID, policy=policy, solver="rk4", ode_steps=ode_steps, total_timesteps=steps,
                              preset="mujoco", progress=False, checkpoint_every=10_000,
                              run_dir=str(folder / f"{policy}-{time.monotonic_ns()}")))
    return summary["elapsed_s"]


def stable_baselines(steps: int) -> float:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    env = VecNormalize(DummyVecEnv([lambda: gym.make(ENV_ID)]), gamma=0.99)
    # The same algorithm as ours: linear learning-rate decay, clipped value loss.
    model = PPO("MlpPolicy", env, learning_rate=lambda remaining: 3e-4 * remaining, n_steps=2048, batch_size=64,
                n_epochs=10, gamma=0.99, gae_lambda=0.95, clip_range=0.2, clip_range_vf=0.2, ent_coef=0.0,
                vf_coef=0.5, max_grad_norm=0.5, device="cpu",
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh), seed=1)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - start
    env.close()
    return seconds


def breakdown(updates: int, rounds: int) -> int:
    """The breakdown and floor of each policy, interleaved over ``rounds`` rounds (each figure the median over
    rounds); exits 1 when mlp's ours / floor misses its target."""
    policies = {"mlp": ("mlp", None), "node-rk4, 1 step": ("node", 1), "node-rk4, 4 steps": ("node", 4)}
    ours, bare = {label: [] for label in policies}, {label: [] for label in policies}
    for round_ in range(1, rounds + 1):
        for label, (policy, ode_steps) in policies.items():
            config = PPOConfig(env_id=ENV_ID, policy=policy, solver="rk4", ode_steps=ode_steps, preset="mujoco",
                               total_timesteps=2048 * updates, progress=False, torch_threads=1)
            ours[label].append(trainer_breakdown(config, updates))
            bare[label].append(floor(config, updates))
        print(f"round {round_} of {rounds} done", flush=True)
    ratios = {label: print_breakdown(f"{label} (median of {rounds} rounds)", median_parts(ours[label]),
                                     median_parts(bare[label]))
              for label in policies}
    met = ratios["mlp"] <= FLOOR_TARGET
    print(f"\nours / floor (mlp):            {ratios['mlp']:.3f}   target <= {FLOOR_TARGET}: "
          f"{'met' if met else 'NOT MET'}")
    return 0 if met else 1


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m node_rl.ppo_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=3, help="PPO updates (of 2048 steps) per run [default: 3]")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds [default: 3]")
    parser.add_argument("--ode-steps", type=int, default=None,
                        help="rk4 steps of the NODE policy's block [default: the PPO default]")
    parser.add_argument("--breakdown", action="store_true",
                        help="print where one update's time goes, for mlp and node (1 and 4 steps), and the floor")
    return parser


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.breakdown:
        return breakdown(args.updates, args.rounds)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        sys.stderr.write("this benchmark compares with Stable-Baselines3: pip install 'node-rl[sb3]'\n")
        return 2
    torch.set_num_threads(1)
    steps = 2048 * args.updates
    sps_ratios, delta_times = [], []
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(1, args.rounds + 1):
            mlp_s = ours("mlp", steps, Path(scratch))
            torch.set_num_threads(1)
            sb3_s = stable_baselines(steps)
            node_s = ours("node", steps, Path(scratch), args.ode_steps)
            sps_ratios.append(sb3_s / mlp_s)
            delta_times.append((node_s - mlp_s) / mlp_s)
            print(f"round {round_}: {steps} steps each; ours mlp {steps / mlp_s:,.0f} SPS, "
                  f"SB3 {steps / sb3_s:,.0f} SPS, "
                  f"ours node-rk4 {steps / node_s:,.0f} SPS", flush=True)
    sps_ratio, delta_time = statistics.median(sps_ratios), statistics.median(delta_times)
    sps_ok, time_ok = sps_ratio >= SPS_TARGET, delta_time <= DELTA_TIME_TARGET
    print(f"SPS ours / SPS SB3 (mlp):      {sps_ratio:.3f}   target >= {SPS_TARGET}: {'met' if sps_ok else 'NOT MET'}")
    print(f"delta_time NODE-rk4 vs mlp:    {delta_time:.3f}   target <= {DELTA_TIME_TARGET}: "
          f"{'met' if time_ok else 'NOT MET'}")
    return 0 if sps_ok and time_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
