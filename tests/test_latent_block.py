import pytest
import torch

import node_rl
from node_rl import LatentODEBlock
from node_rl.solvers import SolverError


@pytest.mark.parametrize("method", ["euler", "rk4", "dopri5", "torchode:tsit5", "radau5", "backward_euler"])
@pytest.mark.parametrize("adjoint", [None, "backsolve", "checkpoint"])
def test_block_runs_forward_and_backward_with_any_kind_of_method(method, adjoint):
    torch.manual_seed(0)
    block = LatentODEBlock(10, 32, latent_dim=8, hidden=16, method=method, adjoint=adjoint)
    x = torch.randn(6, 10)
    y = block(x)
    assert y.shape == (6, 32) and torch.isfinite(y).all()
    y.pow(2).mean().backward()
    for name, parameter in block.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    assert block.nfe >= 1


def test_block_output_is_the_solution_of_its_latent_ode():
    torch.manual_seed(0)
    block = LatentODEBlock(4, 3, latent_dim=5, hidden=7, method="rk4", steps=8, t1=0.5)
    x = torch.randn(2, 4, dtype=torch.float64)
    block = block.double()
    h0 = block.encoder(x)
    reference = node_rl.solve(block.field, h0, torch.tensor([0.0, 0.5], dtype=torch.float64), "dopri5",
                              rtol=1e-10, atol=1e-12)[-1]
    torch.testing.assert_close(block(x), block.decoder(reference), rtol=1e-6, atol=1e-7)
    assert block.last_stats.steps == 8 and block.nfe == 32


def test_field_depends_on_time():
    torch.manual_seed(0)
    block = LatentODEBlock(3, 3, latent_dim=4, hidden=8)
    h = torch.randn(2, 4)
    assert not torch.allclose(block.field(torch.tensor(0.0), h), block.field(torch.tensor(1.0), h))
    # One time per row (per-sample methods) broadcasts the same way.
    per_row = block.field(torch.tensor([[0.0], [1.0]]), h)
    torch.testing.assert_close(per_row[1], block.field(torch.tensor(1.0), h)[1])


def test_reconstruction_loss_trains_the_encoder():
    torch.manual_seed(0)
    block = LatentODEBlock(6, 4, latent_dim=3, hidden=8, reconstruction=True)
    x = torch.randn(5, 6)
    block(x)
    loss = block.reconstruction_loss(x)
    loss.backward()
    assert loss.item() > 0 and block.encoder[0].weight.grad is not None
    assert block.reconstruction.weight.grad is not None
    with pytest.raises(ValueError, match="reconstruction=True"):
        LatentODEBlock(6, 4, latent_dim=3, hidden=8).reconstruction_loss(x)


def test_per_sample_methods_report_the_mean_nfe():
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="torchode:dopri5")
    block(torch.randn(7, 3))
    assert block.last_stats.nfe.shape == (7,)
    assert block.nfe == pytest.approx(float(block.last_stats.nfe.float().mean()))


@pytest.mark.parametrize("kwargs, message", [
    (dict(method="rk5"), "unknown method 'rk5'"),
    (dict(method="dopri5", steps=4), "steps applies to fixed-step methods"),
    (dict(steps=0), "steps must be a positive int"),
    (dict(latent_dim=0), "latent_dim must be a positive int"),
    (dict(t1=-1.0), "t1 must be a positive finite number"),
])
def test_bad_block_arguments(kwargs, message):
    arguments = dict(latent_dim=4, hidden=8) | kwargs
    with pytest.raises(ValueError, match=message):
        LatentODEBlock(3, 2, **arguments)


@pytest.mark.parametrize("shape", [(3,), (1, 2, 3), ()])
def test_block_refuses_inputs_that_are_not_rows(shape):
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8)
    for run in (block, block.bound()):
        with pytest.raises(ValueError, match=r"\(batch, in_features\) inputs, here \(B, 3\) with B >= 1, got shape"):
            run(torch.randn(shape))
    with pytest.raises(TypeError, match=r"takes a torch.Tensor of shape \(batch, in_features=3\), got list"):
        block([[0.0, 1.0, 2.0]])


# An empty batch used to pass unchecked: rk4 returned an empty output, dopri5 reported a step-size underflow,
# torchode and radau5 failed inside torch.reshape.
@pytest.mark.parametrize("method", ["rk4", "dopri5", "torchode:tsit5", "radau5", "backward_euler"])
def test_block_refuses_an_empty_batch_as_solve_refuses_an_empty_state(method):
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method=method, reconstruction=True)
    empty = torch.zeros(0, 3)
    with pytest.raises(ValueError, match=r"empty batch \(shape \(0, 3\)\); a batch needs at least one row"):
        block(empty)
    with pytest.raises(ValueError, match="empty batch"):
        block.reconstruction_loss(empty)
    with pytest.raises(ValueError, match="y0 has no elements"):  # what the block's check stands in for
        node_rl.solve(block.field, block.encoder(empty), torch.tensor([0.0, 1.0]), method)


def test_the_bound_block_refuses_an_empty_batch_too():
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="rk4")
    bound = block.bound()
    assert bound is not block
    with pytest.raises(ValueError, match="empty batch"):
        bound(torch.zeros(0, 3))


@pytest.mark.parametrize("width", [0, 2, 4])
def test_block_refuses_rows_of_the_wrong_width(width):
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8)
    message = rf"built with in_features=3, got rows of {width} \(shape \(2, {width}\)\)"
    for run in (block, block.bound()):
        with pytest.raises(ValueError, match=message):
            run(torch.zeros(2, width))


@pytest.mark.parametrize("method", ["rk4", "dopri5", "torchode:tsit5"])
def test_block_names_a_non_finite_input_as_bad_input(method):
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method=method)
    x = torch.zeros(2, 3)
    x[1, 2] = float("nan")
    for run in (block, block.bound()):
        with pytest.raises(ValueError, match="input with nan or inf values; its rows must be finite") as caught:
            run(x)
        assert isinstance(caught.value.__cause__, SolverError)  # the solve's own report, kept as the cause


def test_block_copies_and_pickles_after_a_pass_with_a_graph():
    import copy
    import io
    import pickle

    for method in ("rk4", "dopri5", "torchode:tsit5"):
        block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method=method, reconstruction=True)
        x = torch.randn(5, 3)
        block(x).sum().backward()
        twin = copy.deepcopy(block)
        restored = pickle.loads(pickle.dumps(block))
        buffer = io.BytesIO()
        torch.save(block, buffer)
        for other in (twin, restored):
            torch.testing.assert_close(other(x), block(x))


def test_torchdiffeq_fixed_grid_methods_get_a_step_size():
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="torchdiffeq:rk4", steps=5)
    block(torch.randn(4, 3))
    assert block.last_stats.steps == 5 and block.nfe == 20


def test_numpy_backed_methods_need_backsolve_at_construction():
    with pytest.raises(ValueError, match="adjoint='backsolve'"):
        LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="scipy:BDF")
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="scipy:BDF", adjoint="backsolve")
    block(torch.randn(2, 3)).sum().backward()
    assert block.field.output.weight.grad is not None


def test_reconstruction_loss_recomputes_when_the_cached_pass_is_stale():
    torch.manual_seed(0)
    block = LatentODEBlock(4, 2, latent_dim=3, hidden=8, reconstruction=True)
    x = torch.randn(6, 4)
    with torch.no_grad():
        block(x)
    block.reconstruction_loss(x).backward()  # the no-grad pass cannot give gradients: recomputed
    assert block.encoder[0].weight.grad is not None
    block(x)
    x.mul_(10)
    fresh = LatentODEBlock.reconstruction_loss(block, x.clone())
    torch.testing.assert_close(block.reconstruction_loss(x), fresh)


def test_t1_keeps_its_precision_in_float64():
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, t1=0.1).double()
    block(torch.randn(2, 3, dtype=torch.float64))
    assert block._time_span(torch.zeros(1, dtype=torch.float64))[1].item() == 0.1


def test_hooks_on_the_field_still_run_and_give_the_same_output():
    block = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="rk4", steps=2)
    x = torch.randn(5, 3)
    plain = block(x)
    calls = []
    handle = block.field.register_forward_hook(lambda module, args, output: calls.append(output.shape))
    hooked = block(x)
    handle.remove()
    assert len(calls) == 8  # 2 rk4 steps x 4 stages, each through Module.__call__
    torch.testing.assert_close(hooked, plain)


def test_a_fixed_grid_block_traces_into_one_graph_for_torch_compile():
    """Under torch.compile the block runs its stepper over float times, without the solve entry's host syncs
    (reading the times, the finiteness check), so PPO's --compile gets one graph; the numbers are eager's."""
    block = LatentODEBlock(5, 3, latent_dim=4, hidden=8, method="rk4", steps=2)
    assert block.traceable and not LatentODEBlock(5, 3, latent_dim=4, hidden=8, method="dopri5").traceable
    x = torch.randn(6, 5)
    torch._dynamo.reset()
    assert torch._dynamo.explain(block)(x).graph_break_count == 0
    traced = torch.compile(block, backend="eager")  # dynamo's trace, run by eager torch: same ops, same bits
    assert torch.equal(traced(x), block(x))


def test_the_bound_block_is_the_block_to_the_bit_and_reports_a_diverged_state_as_the_solve_does():
    block = LatentODEBlock(5, 3, latent_dim=4, hidden=8, method="rk4", steps=3, t1=0.3)  # 0.3: not a float32
    x = torch.randn(6, 5)
    bound = block.bound()
    assert bound is not block and torch.equal(bound(x), block(x)) and block.nfe == 12
    with torch.no_grad():
        block.field.output.bias.fill_(float("inf"))
    with pytest.raises(SolverError, match="non-finite"):
        block.bound()(x)
    adaptive = LatentODEBlock(5, 3, latent_dim=4, hidden=8, method="dopri5")
    assert adaptive.bound() is adaptive  # only in-house fixed-grid methods are bound


def test_the_bound_layers_are_their_forwards_to_the_bit():
    """The speed layer (node_rl.latent.fast_paths) changes no number: each ``bound()`` is its module's forward."""
    from node_rl.latent import LinearTanh, TimeDependentField

    torch.manual_seed(0)
    field, layer = TimeDependentField(4, 8), LinearTanh(5, 4)
    block = LatentODEBlock(5, 3, latent_dim=4, hidden=8, method="rk4", steps=3)
    x, h = torch.randn(6, 5), torch.randn(6, 4)
    with torch.no_grad():
        assert torch.equal(block.bound()(x), block(x))
        for t in (torch.tensor(0.3), torch.rand(6, 1)):  # one time, or one per row
            assert torch.equal(field.bound()(t, h), field(t, h))
            assert torch.equal(field.bound()(t, h[None]), field(t, h[None]))  # not 2-d: the forward itself
        assert torch.equal(layer.bound()(x), layer(x)) and torch.equal(layer.bound()(x[None]), layer(x[None]))
        assert torch.equal(layer(x), layer[1](layer[0](x)))  # the functional ops are the children's


def test_a_block_pickled_by_0_1_0_loads_and_runs_as_a_block_built_now():
    """tests/data holds ``torch.save(block)`` of a block made at 0.1.0 (before node_rl.latent), whose pickle names
    node_rl.latent_ode and node_rl.latent_layers: their forwarding names load it, and it computes what a block
    built now with its settings and weights computes."""
    from pathlib import Path

    path = Path(__file__).parent / "data" / "latent_block_pickled_at_0.1.0.pt"
    old = torch.load(path, weights_only=False)  # our own fixture, not a user's file
    assert type(old) is LatentODEBlock
    new = LatentODEBlock(3, 2, latent_dim=4, hidden=8, method="rk4", steps=2, reconstruction=True)
    new.load_state_dict(old.state_dict())
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(old(x), new(x))
    assert old.nfe == new.nfe
