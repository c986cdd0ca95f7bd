"""``python -m node_rl.evaluate RUN_DIR``: runs a trained policy for some episodes and reports the returns.

The policy sees observations normalized with the statistics saved in the run's
checkpoint (frozen, as at the end of training), not with fresh ones. It takes the most likely
action by default, as ``load_policy(...).act``, compare's evaluation and SB3's ``evaluate_policy`` do;
``--stochastic`` samples instead. ``--video``
records the first episode (needs ``pip install moviepy``; MuJoCo renders headless
with ``MUJOCO_GL=egl`` or ``MUJOCO_GL=osmesa``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .dataclass_cli import OneLineErrorParser, write_error
from .policy import EVALUATION_SEED_OFFSET, load_policy, rng_devices, seed_generators
from .ppo.checks import resolve_device
from .ppo.envs import add_allow_import, allow_import, make_env

PROG = "python -m node_rl.evaluate"


class RenderingUnavailable(RuntimeError):
    pass


# What moviepy writes with its default codec for the extension (``.avi`` would need a codec named).
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".webm", ".ogv")


def check_video_path(video: str) -> None:
    """Before any episode runs: a file moviepy can write, in a folder that exists."""
    folder = Path(video).resolve().parent
    if Path(video).suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"--video {video}: the file must end in one of {', '.join(VIDEO_SUFFIXES)}")
    if not folder.exists():
        raise ValueError(f"--video {video}: the folder {folder} does not exist")
    if not folder.is_dir():
        raise ValueError(f"--video {video}: {folder} is a file, not a folder")


def _render_check(env) -> np.ndarray:
    try:
        env.reset(seed=0)
        frame = env.render()
    except Exception as error:  # GL back ends fail in many ways (AttributeError, FatalError, ImportError...)
        gl = os.environ.get("MUJOCO_GL", "unset")
        raise RenderingUnavailable(
            f"rendering is unavailable here ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''}; "
            f"MUJOCO_GL={gl}). Headless MuJoCo renders with MUJOCO_GL=egl or MUJOCO_GL=osmesa, e.g. "
            f"MUJOCO_GL=egl {PROG} ...") from None
    if frame is None:
        raise RenderingUnavailable("the environment returned no frame for render_mode='rgb_array'")
    return frame


def evaluate(run_dir: str, episodes: int = 10, deterministic: bool = True, video: Optional[str] = None,
             seed: Optional[int] = None, device: str = "cpu", warn_if_elsewhere: bool = True) -> dict:
    """Returns ``{"returns": [...], "lengths": [...], "mean_return", "std_return", "mean_length",
    "deterministic"}``.

    ``deterministic``: take the most likely action (the default); False samples from the policy.

    ``warn_if_elsewhere``: one line on stderr when the run was trained on another machine or versions."""
    if episodes < 1:
        raise ValueError(f"--episodes must be a positive integer; got {episodes}")
    if seed is not None and seed < 0:
        raise ValueError(f"--seed must be a non-negative integer; got {seed}")
    if video is not None:
        check_video_path(video)
    device = resolve_device(device)
    policy = load_policy(run_dir, device, warn_if_elsewhere=warn_if_elsewhere)
    config, agent, normalizer = policy.config, policy.agent, policy.normalizer
    if video is not None:
        try:
            from moviepy import ImageSequenceClip  # moviepy >= 2
        except ImportError:
            try:
                from moviepy.editor import ImageSequenceClip  # moviepy 1.x
            except ImportError:
                raise ValueError("--video needs moviepy: pip install moviepy") from None
    env = make_env(config.env_id, config.max_episode_steps, render_mode="rgb_array" if video else None)
    frames = []
    seed = config.seed + EVALUATION_SEED_OFFSET if seed is None else seed
    returns, lengths = [], []
    # Sampled actions repeat with the seed, as the environments do. The seeded RNG is this call's own:
    # fork_rng restores the caller's (compare, a notebook, a training script) when the evaluation ends.
    try:
        if video is not None:
            _render_check(env)
        with torch.random.fork_rng(devices=rng_devices(device)):
            seed_generators(seed, device)
            for episode in range(episodes):
                raw_obs, _ = env.reset(seed=seed + episode)
                done, total, length = False, 0.0, 0
                while not done:
                    if video is not None and episode == 0:
                        frames.append(env.render())
                    obs = torch.from_numpy(normalizer(raw_obs[None], update=False)).to(device)
                    with torch.no_grad():
                        action = agent.act_deterministic(obs) if deterministic else agent.act(obs)[0]
                    raw_obs, reward, terminated, truncated, _ = env.step(agent.to_env(action)[0])
                    total, length, done = total + float(reward), length + 1, terminated or truncated
                returns.append(total)
                lengths.append(length)
    finally:
        env.close()
    if video is not None:
        fps = env.metadata.get("render_fps", 30)
        ImageSequenceClip(frames, fps=fps).write_videofile(video, logger=None)
    return {"env_id": config.env_id, "episodes": episodes, "deterministic": deterministic, "returns": returns,
            "lengths": lengths, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "mean_length": float(np.mean(lengths)), "video": video}


def main(argv=None) -> int:
    parser = OneLineErrorParser(prog=PROG, description="Evaluate a trained run with its saved normalization.",
                                allow_abbrev=False)
    parser.add_argument("run_dir", help="a run folder written by python -m node_rl.ppo")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run [default: 10]")
    actions = parser.add_mutually_exclusive_group()
    actions.add_argument("--stochastic", dest="deterministic", action="store_false",
                         help="sample actions from the policy [default: take the most likely action]")
    # What evaluate does without a flag; still accepted so that scripts written when sampling was the default work.
    actions.add_argument("--deterministic", dest="deterministic", action="store_true",
                         help="take the most likely action (the default; accepted for older scripts)")
    parser.set_defaults(deterministic=True)
    parser.add_argument("--video", default=None, help="write the first episode to this .mp4 file")
    parser.add_argument("--seed", type=int, default=None, help="seed of the first episode [default: run seed + 10000]")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto [default: cpu]")
    add_allow_import(parser)
    args = parser.parse_args(argv)
    allow_import(*args.allow_import)
    try:
        result = evaluate(args.run_dir, args.episodes, args.deterministic, args.video, args.seed, args.device)
    except (ValueError, RenderingUnavailable) as error:
        write_error(PROG, error)
        return 2
    print(f"{result['env_id']}: mean return {result['mean_return']:.2f} +- {result['std_return']:.2f} over "
          f"{args.episodes} episodes (mean length {result['mean_length']:.1f}; "
          f"{'deterministic' if result['deterministic'] else 'sampled'} actions)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
