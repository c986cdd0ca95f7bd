"""``python -m node_rl.export RUN_DIR --onnx policy.onnx``: a trained policy as a static graph.

The graph maps a batch of raw (flattened) observations to the deterministic actions that
``evaluate`` (by default) and ``load_policy(...).act`` take, with everything in it:

- the saved observation normalization, folded in as constants (in float64, as the trainer
  computes it);
- the MLP or neural-ODE torso, with a fixed-step solver unrolled step by step (euler,
  midpoint, rk4 and their torchdiffeq spellings, heun2, heun3, registered tableaux);
- the action head's most likely action, in the environment's form (Box actions clipped to
  the bounds, Discrete indices offset by the space's start).

The batch dimension is dynamic. An adaptive or implicit solver has no static graph (its
step count depends on the state), so such runs are refused. There is no TorchScript
export: torch 2.13 deprecates ``torch.jit`` (its trace and load warn on every call), and
ONNX serves the same deployments without PyTorch.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from .adapters.distributions import BernoulliHead, CategoricalHead, DiagGaussianHead, MultiCategoricalHead
from .dataclass_cli import OneLineErrorParser, write_error
from .latent import LatentODEBlock
from .policy import Policy, load_policy
from .solvers import info, registry
from .solvers.explicit.runge_kutta import FixedGridRK
from .solvers.torchdiffeq_api.grid import STEPPERS as TORCHDIFFEQ_STEPPERS
from .solvers.torchdiffeq_api.grid import step_size_grid

PROG = "python -m node_rl.export"


class NotExportable(ValueError):
    """The run's policy has no static graph (an adaptive or implicit solver)."""


class UnrolledBlock(nn.Module):
    """A ``LatentODEBlock`` with its fixed-step solve written out: encoder, each step, decoder."""

    def __init__(self, block: LatentODEBlock, stepper: FixedGridRK, grid: list[float]):
        super().__init__()
        self.encoder, self.field, self.decoder = block.encoder, block.field, block.decoder
        self.stepper = stepper
        nodes = stepper._nodes
        self.plans = [stepper.scaled_plans(b - a) for a, b in zip(grid, grid[1:])]
        times = [a + c * (b - a) for a, b in zip(grid, grid[1:]) for c in nodes]
        self.register_buffer("stage_times", torch.tensor(times, dtype=torch.float32), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.encoder(x)
        times, stages = self.stage_times.unbind(0), self.stepper.stages
        for step, plans in enumerate(self.plans):
            h = self.stepper.step(self.field, h, times[step * stages:(step + 1) * stages], *plans)
        return self.decoder(h)


def unrolled(block: LatentODEBlock) -> UnrolledBlock:
    """The block with its solver unrolled; NotExportable for an adaptive, implicit or multistep one."""
    method = info(block.method)
    stepper = registry.get(block.method).integrate
    name = block.method.split(":")[-1]
    if not method.adaptive and not method.implicit and isinstance(stepper, FixedGridRK):
        steps = block._config.options["steps"]
        return UnrolledBlock(block, stepper, [block.t1 * i / steps for i in range(steps + 1)])
    if method.backend == "torchdiffeq" and not method.adaptive and name in TORCHDIFFEQ_STEPPERS:
        # The grid torchdiffeq steps on for the block's [0, t1] (float32, as the block passes it).
        grid = step_size_grid(torch.tensor([0.0, block.t1]), block._config.step_size).tolist()
        return UnrolledBlock(block, TORCHDIFFEQ_STEPPERS[name], grid)
    kind = "adaptive" if method.adaptive else "implicit" if method.implicit else "multistep"
    raise NotExportable(
        f"the run's solver {block.method} is {kind}: its step count depends on the state, so it has no static "
        "graph; retrain (or train a copy) with a fixed-step solver, e.g. --solver rk4, to export")


def _unroll_blocks_in(module: nn.Module) -> None:
    """Replaces every LatentODEBlock inside ``module`` by its unrolled form."""
    for name, child in list(module.named_children()):
        if isinstance(child, LatentODEBlock):
            setattr(module, name, unrolled(child))
        else:
            _unroll_blocks_in(child)


class ExportedPolicy(nn.Module):
    """Raw flattened observations ``(B, n)`` -> deterministic actions in the environment's form."""

    def __init__(self, policy: Policy):
        super().__init__()
        agent = copy.deepcopy(policy.agent).cpu()  # the policy's own networks stay as they are
        _unroll_blocks_in(agent)
        self.torso, self.actor, self.head = agent.shared_torso, agent.actor, agent.head
        normalizer = policy.normalizer
        self.normalize, self.clip = normalizer.enabled, float(normalizer.clip)
        stats = normalizer.stats
        self.register_buffer("mean", torch.tensor(stats.mean, dtype=torch.float64))
        self.register_buffer("scale", torch.tensor(1 / np.sqrt(stats.var + normalizer.epsilon), dtype=torch.float64))
        head = self.head
        if isinstance(head, DiagGaussianHead):
            self.register_buffer("low", torch.tensor(head.low, dtype=torch.float32))
            self.register_buffer("high", torch.tensor(head.high, dtype=torch.float32))
        if isinstance(head, MultiCategoricalHead):
            self.register_buffer("start", torch.tensor(head.start, dtype=torch.int64))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.to(torch.float64)
        if self.normalize:
            x = torch.clamp((x - self.mean) * self.scale, -self.clip, self.clip)
        x = x.to(torch.float32)
        features = x if self.torso is None else self.torso(x)
        action = self.head.mode(self.actor(features))
        return self._in_env_form(action)

    def _in_env_form(self, action: torch.Tensor) -> torch.Tensor:
        head = self.head
        if isinstance(head, CategoricalHead):
            return action + head.start
        if isinstance(head, DiagGaussianHead):
            clipped = torch.minimum(torch.maximum(action, self.low), self.high)
            if head.integer_actions:
                clipped = torch.round(clipped)
            return clipped.reshape(-1, *head.shape)
        if isinstance(head, MultiCategoricalHead):
            return (action + self.start).reshape(-1, *head.shape)
        if isinstance(head, BernoulliHead):
            return action.reshape(-1, *head.shape)
        raise NotExportable(f"no export for the action head {type(head).__name__}")


def exported_module(policy: Policy) -> ExportedPolicy:
    return ExportedPolicy(policy).eval()


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter's notices that mean nothing to a user (optional torchvision kernels it skips, a pytree
    deprecation inside torch), and nothing else."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


def export_onnx(policy: Policy, path: str) -> ExportedPolicy:
    """Writes the policy's graph to ``path`` (ONNX, input ``obs`` (batch, n) float32, output ``action``)."""
    module = exported_module(policy)
    example = torch.zeros(2, _observation_size(policy), dtype=torch.float32)
    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(module, (example,), input_names=["obs"], output_names=["action"],
                                    dynamic_shapes=({0: torch.export.Dim("batch")},), dynamo=True, verbose=False)
    program.save(path)
    return module


def _observation_size(policy: Policy) -> int:
    return int(spaces.flatdim(policy.observation_space))


def onnxruntime_agreement(path: str, module: ExportedPolicy, size: int, batch: int = 64) -> Optional[float]:
    """The largest difference between onnxruntime's actions and torch's on random observations (None without
    onnxruntime installed)."""
    try:
        import onnxruntime
    except ImportError:
        return None
    obs = np.random.default_rng(0).normal(size=(batch, size)).astype(np.float32)
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    (theirs,) = session.run(None, {session.get_inputs()[0].name: obs})
    with torch.no_grad():
        ours = module(torch.from_numpy(obs)).numpy()
    return float(np.abs(theirs.astype(np.float64) - ours.astype(np.float64)).max())


def main(argv=None) -> int:
    parser = OneLineErrorParser(prog=PROG, description="Export a trained policy as a static graph.",
                                allow_abbrev=False)
    parser.add_argument("run_dir", help="a run folder written by python -m node_rl.ppo")
    parser.add_argument("--onnx", required=True, metavar="FILE", help="write the ONNX graph to this file")
    args = parser.parse_args(argv)
    try:
        folder = Path(args.onnx).resolve().parent
        if not folder.is_dir():
            raise ValueError(f"--onnx {args.onnx}: the folder {folder} does not exist")
        _require_onnx()
        policy = load_policy(args.run_dir)
        size = _observation_size(policy)
        module = export_onnx(policy, args.onnx)
        difference = onnxruntime_agreement(args.onnx, module, size)
        check = "" if difference is None else f"; onnxruntime agrees with torch to {difference:.1e} on 64 random rows"
        print(f"wrote {args.onnx}: obs (batch, {size}) float32 -> action{check}")
    except ValueError as error:
        write_error(PROG, error)
        return 2
    return 0


def _require_onnx() -> None:
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError:
        raise ValueError("--onnx needs the onnx extra: pip install 'node-rl[onnx]'") from None


if __name__ == "__main__":
    raise SystemExit(main())
