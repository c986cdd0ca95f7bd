"""``python -m node_rl.bench ppo``: training speed of our PPO against Stable-Baselines3, and NODE-PPO's overhead.

On HalfCheetah-v5 with CleanRL's MuJoCo hyperparameters (1 env, 2048 steps per
update, 10 epochs of 32 minibatches, observation normalization and reward
scaling), one CPU thread each, it trains in turn, for the same number of steps:

- our PPO with the MLP policy;
- Stable-Baselines3's PPO with the same settings and network (VecNormalize for the
  normalization; needs ``pip install 'node-rl[sb3]'``);
- our NODE-PPO (rk4, the default block) with 1 and with 4 solver steps;

and ours again with ``--compile``.

The runs are interleaved over ``--rounds`` rounds and each ratio is the median of
the per-round ratios, so a slow spell on a shared machine hits all of them. It prints

    SPS ours / SPS SB3 (mlp)          target >= 2.0
    delta_time node-rk4 vs mlp        (T_node - T_mlp) / T_mlp, target <= 0.15
    delta_time node-rk4, 4 steps      target <= 0.5

each also with ``--compile`` (NODE against the compiled MLP), and exits 1 when a target is missed
both ways. Setup (building envs and networks) is not timed, nor is compiling: a first, untimed
run of each compiled network compiles (its time is printed).

``--scaling`` instead prints SPS with 1 and 8 envs, sync and async, ours and SB3's side by side
(the batch stays 2048 steps: 8 envs take 256 steps each).

``--breakdown`` instead prints where one update's time goes and the floor under it, for mlp and
node-rk4 with 1 and 4 steps (``node_rl/bench/ppo_breakdown.py``), with the target ours / floor <= 1.3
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

from ..ppo import PPOConfig, train
from ..ppo.envs import drop_model_file_notices
from .ppo_breakdown import floor, median_parts, print_breakdown, trainer_breakdown

ENV_ID = "HalfCheetah-v5"
BATCH = 2048  # steps per update, as CleanRL's MuJoCo settings have it
SPS_TARGET = 2.0
DELTA_TIME_TARGET = 0.15
DELTA_TIME_4_STEPS_TARGET = 0.5
FLOOR_TARGET = 1.3


def _config(policy: str, steps: int, ode_steps=None, num_envs: int = 1, vector: str = "sync",
            compile: bool = False, run_dir=None) -> PPOConfig:
    return PPOConfig(env_id=ENV_ID, policy=policy, solver="rk4", ode_steps=ode_steps, total_timesteps=steps,
                     preset="mujoco", num_envs=num_envs, num_steps=BATCH // num_envs, vector=vector,
                     compile=compile, progress=False, checkpoint_every=10_000, torch_threads=1,
                     run_dir=None if run_dir is None else str(run_dir))


def ours(folder: Path, policy: str, steps: int, **settings) -> float:
    """Seconds our PPO took to train ``steps`` steps (its own elapsed time, setup excluded)."""
    run_dir = folder / f"{policy}-{time.monotonic_ns()}"
    return train(_config(policy, steps, run_dir=run_dir, **settings))["elapsed_s"]


def stable_baselines(steps: int, num_envs: int = 1, vector: str = "sync") -> float:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    vector_env = SubprocVecEnv if vector == "async" else DummyVecEnv
    env = VecNormalize(vector_env([lambda: gym.make(ENV_ID)] * num_envs), gamma=0.99)
    # The same algorithm as ours: linear learning-rate decay, clipped value loss.
    model = PPO("MlpPolicy", env, learning_rate=lambda remaining: 3e-4 * remaining, n_steps=BATCH // num_envs,
                batch_size=64, n_epochs=10, gamma=0.99, gae_lambda=0.95, clip_range=0.2, clip_range_vf=0.2,
                ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, device="cpu",
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh), seed=1)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - start
    env.close()
    torch.set_num_threads(1)  # SB3 sets its own thread count; ours runs with one
    return seconds


def _verdict(met: bool) -> str:
    return "met" if met else "NOT MET"


# (label, policy, ode_steps, compile) of the runs in each round of ``speed``
RUNS = (("mlp", "mlp", None, False), ("mlp --compile", "mlp", None, True), ("node-rk4", "node", 1, False),
        ("node-rk4, 4 steps", "node", 4, False), ("node-rk4 --compile", "node", 1, True),
        ("node-rk4, 4 steps --compile", "node", 4, True))


def speed(updates: int, rounds: int) -> int:
    """The SPS ratio against SB3 and NODE-PPO's delta_time, interleaved over ``rounds`` rounds."""
    steps = BATCH * updates
    ratios = {name: [] for name in ("sps", "sps --compile", "delta", "delta 4", "delta --compile",
                                    "delta 4 --compile")}
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        for label, policy, ode_steps, compile in RUNS:
            if compile:  # compiled once per process and network: not timed below
                start = time.perf_counter()
                ours(folder, policy, BATCH, ode_steps=ode_steps, compile=True)
                print(f"{label}: the first run (compiling, one update) took {time.perf_counter() - start:.1f} s",
                      flush=True)
        for round_ in range(1, rounds + 1):
            seconds = {label: ours(folder, policy, steps, ode_steps=ode_steps, compile=compile)
                       for label, policy, ode_steps, compile in RUNS}
            seconds["SB3"] = stable_baselines(steps)
            mlp, compiled = seconds["mlp"], seconds["mlp --compile"]
            ratios["sps"].append(seconds["SB3"] / mlp)
            ratios["sps --compile"].append(seconds["SB3"] / compiled)
            ratios["delta"].append((seconds["node-rk4"] - mlp) / mlp)
            ratios["delta 4"].append((seconds["node-rk4, 4 steps"] - mlp) / mlp)
            ratios["delta --compile"].append((seconds["node-rk4 --compile"] - compiled) / compiled)
            ratios["delta 4 --compile"].append((seconds["node-rk4, 4 steps --compile"] - compiled) / compiled)
            print(f"round {round_}: {steps} steps each; SPS " + ", ".join(
                f"{label} {steps / elapsed:,.0f}" for label, elapsed in seconds.items()), flush=True)
    median = {name: statistics.median(values) for name, values in ratios.items()}
    checks = (("SPS ours / SPS SB3 (mlp)", "sps", SPS_TARGET, True),
              ("  the same, ours with --compile", "sps --compile", SPS_TARGET, True),
              ("delta_time node-rk4 vs mlp", "delta", DELTA_TIME_TARGET, False),
              ("  the same, both with --compile", "delta --compile", DELTA_TIME_TARGET, False),
              ("delta_time node-rk4, 4 steps", "delta 4", DELTA_TIME_4_STEPS_TARGET, False),
              ("  the same, both with --compile", "delta 4 --compile", DELTA_TIME_4_STEPS_TARGET, False))
    met = {}
    for text, name, target, at_least in checks:
        value = median[name]
        met[name] = value >= target if at_least else value <= target
        print(f"{text + ':':<38} {value:7.3f}   target {'>=' if at_least else '<='} {target}: "
              f"{_verdict(met[name])}")
    # Each target counts as met when the default or --compile meets it (both are one flag away).
    all_met = all(met[name] or met[name + " --compile"] for name in ("sps", "delta", "delta 4"))
    return 0 if all_met else 1


SCALING = ((1, "sync"), (8, "sync"), (8, "async"))


def scaling(updates: int, rounds: int) -> int:
    """SPS of ours and SB3 with 1 and 8 envs, sync and async (median over rounds)."""
    steps = BATCH * updates
    sps = {(n, vector, who): [] for n, vector in SCALING for who in ("ours", "sb3")}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(1, rounds + 1):
            for num_envs, vector in SCALING:
                sps[num_envs, vector, "ours"].append(
                    steps / ours(Path(scratch), "mlp", steps, num_envs=num_envs, vector=vector))
                sps[num_envs, vector, "sb3"].append(steps / stable_baselines(steps, num_envs, vector))
            print(f"round {round_} of {rounds} done", flush=True)
    print(f"\nHalfCheetah-v5, mlp, {steps} steps a run, batch {BATCH}; SPS, median of {rounds} rounds")
    print(f"  {'envs':>4}  {'vector':<6}  {'ours':>7}  {'SB3':>7}  ours / SB3")
    for num_envs, vector in SCALING:
        mine, theirs = (statistics.median(sps[num_envs, vector, who]) for who in ("ours", "sb3"))
        print(f"  {num_envs:>4}  {vector:<6}  {mine:7,.0f}  {theirs:7,.0f}  {mine / theirs:9.2f}")
    return 0


def breakdown(updates: int, rounds: int) -> int:
    """The breakdown and floor of each policy, interleaved over ``rounds`` rounds (each figure the median over
    rounds); exits 1 when mlp's ours / floor misses its target."""
    policies = {"mlp": ("mlp", None), "node-rk4, 1 step": ("node", 1), "node-rk4, 4 steps": ("node", 4)}
    ours_parts, bare = {label: [] for label in policies}, {label: [] for label in policies}
    for round_ in range(1, rounds + 1):
        for label, (policy, ode_steps) in policies.items():
            config = _config(policy, BATCH * updates, ode_steps=ode_steps)
            ours_parts[label].append(trainer_breakdown(config, updates))
            bare[label].append(floor(config, updates))
        print(f"round {round_} of {rounds} done", flush=True)
    ratios = {label: print_breakdown(f"{label} (median of {rounds} rounds)", median_parts(ours_parts[label]),
                                     median_parts(bare[label]))
              for label in policies}
    met = ratios["mlp"] <= FLOOR_TARGET
    print(f"\nours / floor (mlp):            {ratios['mlp']:.3f}   target <= {FLOOR_TARGET}: {_verdict(met)}")
    return 0 if met else 1


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m node_rl.bench ppo", description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=3, help="PPO updates (of 2048 steps) per run [default: 3]")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds [default: 3]")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--breakdown", action="store_true",
                      help="print where one update's time goes, for mlp and node (1 and 4 steps), and the floor")
    mode.add_argument("--scaling", action="store_true",
                      help="print SPS with 1 and 8 envs, sync and async, ours and SB3's (needs [sb3])")
    return parser


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    drop_model_file_notices()  # SB3's side makes its HalfCheetah envs with gym.make, outside our make_env
    if args.breakdown:
        return breakdown(args.updates, args.rounds)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        sys.stderr.write("this benchmark compares with Stable-Baselines3: pip install 'node-rl[sb3]'\n")
        return 2
    torch.set_num_threads(1)
    return scaling(args.updates, args.rounds) if args.scaling else speed(args.updates, args.rounds)


if __name__ == "__main__":
    raise SystemExit(main())
