"""The events row of ``python -m node_rl.bench solvers``: torchdiffeq's bouncing-ball example through
node_rl.odeint_event and torchdiffeq.odeint_event, timed side by side (node_rl/bench/bouncing_ball.py). The
bench itself takes a minute at its smallest sizes; this runs its events row as the bench does."""

import math

from node_rl.bench import bouncing_ball, solvers


def test_the_events_row_runs_as_the_bench_runs_it():
    (name, ratio, target, met), = bouncing_ball.rows(solvers.interleaved_seconds, solvers.paired_ratio, 2,
                                                     solvers.measure_row)
    assert name == "events: bouncing ball (odeint_event, tuple state, grads)"
    assert math.isfinite(ratio) and ratio > 0 and target == ">= 1.0" and met == (ratio >= 1.0)


def test_each_contender_runs_the_whole_example():
    """Every bounce, the loss and its backward pass are inside the timed call (the ratio is of all of it)."""
    calls = {}

    def timed(contenders, repeats, inner):
        calls.update({name: fn() for name, fn in contenders.items()})
        return {name: [1.0] for name in contenders}

    bouncing_ball.rows(timed, solvers.paired_ratio, 1, solvers.measure_row)
    for times, state, grads in calls.values():
        assert len(times) == bouncing_ball.BOUNCES and len(state) == 2
        assert len(grads) == 5 and all(g is not None for g in grads)
