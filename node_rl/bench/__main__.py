"""``python -m node_rl.bench``: the list of benchmarks; ``python -m node_rl.bench NAME [ARGS]`` runs one."""

from __future__ import annotations

import importlib
import sys

# name -> (module, what it measures). Listed by hand rather than by importing each module, so that the
# list prints at once (the benches import torch, gymnasium, SB3 or scipy).
BENCHES = {
    "solvers": ("node_rl.bench.solvers", "node_rl.odeint against torchdiffeq.odeint on an MLP field: time, memory; "
                "odeint_event on the bouncing ball"),
    "stiff": ("node_rl.bench.stiff", "radau5 and kvaerno5/3 against scipy's Radau and BDF: steps, nfe, wall time"),
    "stiff-latent": ("node_rl.bench.stiff_latent", "the stiff neural-ODE case of 'stiff' on its own"),
    "block": ("node_rl.bench.block", "LatentODEBlock's forward against its bare parts run by hand"),
    "ppo": ("node_rl.bench.ppo", "our PPO's SPS against SB3, NODE-PPO's overhead (--breakdown: an update's parts)"),
    "compare": ("node_rl.bench.compare", "one grid's wall time with --jobs 1, --jobs 2 and --ray local"),
    "bootstrap": ("node_rl.bench.bootstrap", "the tables' interval digits against the resamples; compare --runs time"),
}
USAGE = "usage: python -m node_rl.bench [NAME [ARGS...]]"


def listing() -> str:
    width = max(map(len, BENCHES))
    lines = [USAGE, "", "benchmarks (run one alone on the machine: each prints ratios measured side by side):"]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in BENCHES.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "list"):
        print(listing())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in BENCHES:
        sys.stderr.write(f"python -m node_rl.bench: error: no benchmark {name!r}; the benchmarks are "
                         f"{', '.join(BENCHES)}\n")
        return 2
    module = importlib.import_module(BENCHES[name][0])
    sys.argv[0] = f"python -m node_rl.bench {name}"  # so that the bench's own --help names this command
    return module.main(rest)


if __name__ == "__main__":
    raise SystemExit(main())
