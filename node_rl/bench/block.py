"""``LatentODEBlock`` benchmark: ``python -m node_rl.bench block``.

The block's forward pass (batch 64, 16 inputs, latent 16, field hidden 64, 4 rk4
steps, 64 outputs) against its bare parts run by hand: the encoder, the 16
vector-field evaluations rk4 needs, and the decoder. Measured side by side in one
run on one CPU thread, as the median over interleaved rounds of the ratio within
each round. Target: <= 1.25 without grad (rollouts). The same ratio with grad
(training) is printed for reference.
"""

from __future__ import annotations

import argparse
import platform

import torch

from ..latent import LatentODEBlock
from .solvers import interleaved_seconds, paired_ratio

BATCH, IN, LATENT, HIDDEN, OUT, STEPS = 64, 16, 16, 64, 64, 4


def run(repeats: int, inner: int):
    torch.manual_seed(0)
    block = LatentODEBlock(IN, OUT, latent_dim=LATENT, hidden=HIDDEN, method="rk4", steps=STEPS)
    x = torch.randn(BATCH, IN)
    h = 1.0 / STEPS
    # rk4's stage times, made once (the solver caches its grid the same way).
    stage_times = (torch.arange(STEPS)[:, None] * h + torch.tensor([0.0, 0.5, 0.5, 1.0]) * h).reshape(-1).unbind(0)

    def bare_parts():
        latent = block.encoder(x)
        for t in stage_times:
            latent = block.field(t, latent)
        return block.decoder(latent)

    with torch.no_grad():
        forward = interleaved_seconds({"bare": bare_parts, "block": lambda: block(x)}, repeats, inner)
    training = interleaved_seconds({"bare": lambda: bare_parts().sum().backward(),
                                    "block": lambda: block(x).sum().backward()}, repeats, inner)
    return paired_ratio(forward, "block", "bare"), paired_ratio(training, "block", "bare"), forward


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--inner", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    forward, training, seconds = run(args.repeats, args.inner)
    print(f"machine: {platform.machine()} {platform.system()}, python {platform.python_version()}, torch "
          f"{torch.__version__}, threads {torch.get_num_threads()}")
    print(f"LatentODEBlock({IN} -> {OUT}, latent {LATENT}, hidden {HIDDEN}, rk4 x {STEPS} steps), batch {BATCH}")
    print(f"fastest ms per call (no grad): bare parts {min(seconds['bare']) * 1e3:.3f}, "
          f"block {min(seconds['block']) * 1e3:.3f}")
    met = forward <= 1.25
    print(f"{'measure':52s} {'ratio':>7s}  {'target':>7s}  met")
    label = "block forward / encoder + 16 f-evals + decoder"
    print(f"{label:52s} {forward:7.3f}  {'<= 1.25':>7s}  {'yes' if met else 'NO'}")
    print(f"{'  (reference) the same, forward + backward':52s} {training:7.3f}  {'-':>7s}")
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
