"""Counts and output digests of the in-house adaptive pairs, shared and per-row steps: a refactor's guard (issue 40).

    PYTHONPATH=/tmp/base python docs/results/adaptive_fingerprint.py > before.txt   # from /tmp/base, a worktree
    python docs/results/adaptive_fingerprint.py > after.txt && diff before.txt after.txt

dopri5, bosh3 and tsit5 in float64 and float32, forward and backward in time, with per_row and without, with and
without step options, at two tolerances (96 solves): each prints its nfe, accepted and rejected steps (per row for
per_row) and a SHA-1 of its outputs; then a per-row gradient and two node_rl.odeint solves.
"""
import hashlib
import torch
import node_rl

torch.manual_seed(0)
F64, F32 = torch.float64, torch.float32


def field(t, y):
    """Rows of different difficulty (pendulums of stiffness 0.5 to 30), time-dependent; ``t`` per row or shared."""
    k = torch.linspace(0.5, 30.0, y.shape[0], dtype=y.dtype)
    time = t.reshape(-1) if t.dim() else t
    return torch.stack([y[:, 1], -k * torch.sin(y[:, 0]) - 0.1 * y[:, 1] + 0.01 * torch.cos(time)], 1)


def digest(x):
    return hashlib.sha1(x.detach().contiguous().numpy().tobytes()).hexdigest()[:12]


def listed(value):
    return value.tolist() if torch.is_tensor(value) else value


OPTIONS = ({"per_row": True}, {"per_row": True, "first_step": 0.01, "max_step": 0.3}, {},
           {"first_step": 0.05, "min_step": 1e-4, "ifactor": 5.0, "dfactor": 0.3, "safety": 0.8})

for dtype in (F64, F32):
    y0 = torch.randn(6, 2, dtype=dtype)
    for method in ("dopri5", "bosh3", "tsit5"):
        for times in ([0.0, 0.7, 1.3, 4.0], [3.0, 1.0, 0.0]):
            t = torch.tensor(times, dtype=dtype)
            for opts in OPTIONS:
                for rtol, atol in ((1e-6, 1e-9), (1e-3, 1e-6)):
                    ys, st = node_rl.solve(field, y0, t, method, rtol=rtol, atol=atol, options=opts, return_stats=True)
                    print(dtype, method, times[0], sorted(opts), rtol, "nfe", listed(st.nfe), "steps", listed(st.steps),
                          "rej", listed(st.rejected), digest(ys))
# a per-row gradient (backprop through the steps), and the odeint drop-in
y0 = torch.randn(4, 2, dtype=F64, requires_grad=True)
ys = node_rl.solve(field, y0, torch.tensor([0.0, 2.0], dtype=F64), "dopri5", options={"per_row": True})
ys.sum().backward()
print("grad", digest(y0.grad))
lin = torch.nn.Linear(3, 3).double()
for dtype in (F32, F64):
    layer = lin.to(dtype)
    z0 = torch.randn(5, 3, dtype=dtype)
    out = node_rl.odeint(lambda t, y, layer=layer: torch.tanh(layer(y)) * torch.cos(t), z0,
                         torch.linspace(0, 3, 7, dtype=dtype), rtol=1e-7, atol=1e-9)
    print("odeint", dtype, digest(out))
