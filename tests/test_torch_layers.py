import copy
import math

import pytest
import torch as th
from torch import nn

from sb3_maddpgk.common.torch_layers import BatchedLinear, BatchedMLP, clip_grad_norm_per_member

M, IN, OUT, ARCH = 3, 4, 2, [5, 6]


def reference_mlps(n: int, in_dim: int, out_dim: int, arch: list[int]) -> list[nn.Sequential]:
    nets = []
    for _ in range(n):
        widths = [in_dim, *arch, out_dim]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.Tanh())
        nets.append(nn.Sequential(*layers))
    return nets


def copy_into_references(batched: BatchedMLP, nets: list[nn.Sequential]) -> None:
    linears = [layer for layer in batched.net if isinstance(layer, BatchedLinear)]
    with th.no_grad():
        for j, net in enumerate(nets):
            for blin, lin in zip(
                linears, [layer for layer in net if isinstance(layer, nn.Linear)], strict=True
            ):
                lin.weight.copy_(blin.weight[j].T)
                lin.bias.copy_(blin.bias[j, 0])


@pytest.fixture
def pair():
    th.manual_seed(0)
    batched = BatchedMLP(M, IN, OUT, ARCH, activation_fn=nn.Tanh).double()
    nets = [net.double() for net in reference_mlps(M, IN, OUT, ARCH)]
    copy_into_references(batched, nets)
    return batched, nets


def member_losses(out: th.Tensor, targets: th.Tensor) -> th.Tensor:
    return ((out - targets) ** 2).mean(dim=(1, 2))


def test_batched_linear_shapes_and_bias_free():
    layer = BatchedLinear(M, IN, OUT)
    assert layer.weight.shape == (M, IN, OUT) and layer.bias.shape == (M, 1, OUT)
    assert layer(th.randn(M, 7, IN)).shape == (M, 7, OUT)
    no_bias = BatchedLinear(M, IN, OUT, bias=False)
    assert no_bias.bias is None
    x = th.randn(M, 7, IN)
    th.testing.assert_close(no_bias(x), th.bmm(x, no_bias.weight))


def test_batched_linear_init_matches_nn_linear_stream():
    th.manual_seed(3)
    layer = BatchedLinear(M, IN, OUT)
    th.manual_seed(3)
    linears = [nn.Linear(IN, OUT) for _ in range(M)]
    for j, lin in enumerate(linears):
        assert th.equal(layer.weight[j].T, lin.weight)
        assert th.equal(layer.bias[j, 0], lin.bias)


def test_batched_linear_init_bounds_like_nn_linear():
    in_features = 50
    layer = BatchedLinear(8, in_features, 40)
    # kaiming_uniform_(a=sqrt(5)) on [out, in] gives U(-1/sqrt(in), 1/sqrt(in)), as the bias.
    bound = 1.0 / math.sqrt(in_features)
    for tensor in (layer.weight, layer.bias):
        assert tensor.abs().max() <= bound
        assert tensor.abs().max() > 0.9 * bound
    assert abs(layer.weight.std().item() - bound / math.sqrt(3)) < 0.1 * bound
    # Members are drawn independently, not copies of one another.
    assert not th.equal(layer.weight[0], layer.weight[1])


def test_batched_mlp_forward_equals_independent_mlps(pair):
    batched, nets = pair
    x = th.randn(M, 9, IN, dtype=th.float64)
    expected = th.stack([net(x[j]) for j, net in enumerate(nets)])
    th.testing.assert_close(batched(x), expected, rtol=0, atol=1e-12)
    th.testing.assert_close(batched(x[:, 0]), expected[:, 0], rtol=0, atol=1e-12)


def test_batched_mlp_gradients_equal_independent_mlps(pair):
    batched, nets = pair
    x = th.randn(M, 9, IN, dtype=th.float64)
    y = th.randn(M, 9, OUT, dtype=th.float64)
    member_losses(batched(x), y).sum().backward()
    for j, net in enumerate(nets):
        ((net(x[j]) - y[j]) ** 2).mean().backward()
    linears = [layer for layer in batched.net if isinstance(layer, BatchedLinear)]
    for j, net in enumerate(nets):
        for blin, lin in zip(linears, [layer for layer in net if isinstance(layer, nn.Linear)], strict=True):
            th.testing.assert_close(blin.weight.grad[j].T, lin.weight.grad, rtol=0, atol=1e-12)
            th.testing.assert_close(blin.bias.grad[j, 0], lin.bias.grad, rtol=0, atol=1e-12)


def test_clip_grad_norm_per_member_equals_separate_clips(pair):
    batched, nets = pair
    x = th.randn(M, 9, IN, dtype=th.float64)
    y = th.randn(M, 9, OUT, dtype=th.float64)
    scales = [1e-4, 1.0, 100.0]
    (member_losses(batched(x), y) * th.tensor(scales, dtype=th.float64)).sum().backward()
    for j, net in enumerate(nets):
        (scales[j] * ((net(x[j]) - y[j]) ** 2).mean()).backward()
    max_norm = 0.5
    norms = clip_grad_norm_per_member(batched, max_norm)
    expected_norms = th.stack([nn.utils.clip_grad_norm_(net.parameters(), max_norm) for net in nets])
    assert norms.shape == (M,)
    th.testing.assert_close(norms, expected_norms)
    # The down-weighted member is below the threshold, the others are clipped.
    assert norms[0] < max_norm < norms[2]
    linears = [layer for layer in batched.net if isinstance(layer, BatchedLinear)]
    for j, net in enumerate(nets):
        for blin, lin in zip(linears, [layer for layer in net if isinstance(layer, nn.Linear)], strict=True):
            th.testing.assert_close(blin.weight.grad[j].T, lin.weight.grad)
            th.testing.assert_close(blin.bias.grad[j, 0], lin.bias.grad)


def test_clip_grad_norm_per_member_inf_norm_and_errors():
    layer = BatchedLinear(2, 3, 2)
    layer(th.randn(2, 4, 3)).pow(2).sum().backward()
    grads = [layer.weight.grad.clone(), layer.bias.grad.clone()]
    norms = clip_grad_norm_per_member([layer.weight, layer.bias], 1e-3, norm_type=float("inf"))
    for j in range(2):
        expected = max(g[j].abs().max() for g in grads)
        th.testing.assert_close(norms[j], expected)
    assert (
        th.stack([layer.weight.grad.abs().amax(dim=(1, 2)), layer.bias.grad.abs().amax(dim=(1, 2))])
        <= 1e-3 + 1e-9
    ).all()
    with pytest.raises(ValueError, match="leading member axis"):
        clip_grad_norm_per_member(
            [th.zeros(2, 3, requires_grad=True), th.zeros(3, 3, requires_grad=True)], 1.0
        )
    with pytest.raises(ValueError, match="max_norm"):
        clip_grad_norm_per_member(layer, -1.0)
    with pytest.raises(ValueError, match="at least one"):
        clip_grad_norm_per_member([], 1.0)


def test_one_adam_over_stacked_weights_equals_independent_adams(pair):
    batched, nets = pair
    opt = th.optim.Adam(batched.parameters(), lr=1e-2)
    ref_opts = [th.optim.Adam(net.parameters(), lr=1e-2) for net in nets]
    max_norm = 0.3
    for _ in range(2):
        x = th.randn(M, 9, IN, dtype=th.float64)
        y = th.randn(M, 9, OUT, dtype=th.float64) * 10
        opt.zero_grad()
        member_losses(batched(x), y).sum().backward()
        clip_grad_norm_per_member(batched, max_norm)
        opt.step()
        for j, (net, ref_opt) in enumerate(zip(nets, ref_opts, strict=True)):
            ref_opt.zero_grad()
            ((net(x[j]) - y[j]) ** 2).mean().backward()
            nn.utils.clip_grad_norm_(net.parameters(), max_norm)
            ref_opt.step()
    x = th.randn(M, 5, IN, dtype=th.float64)
    expected = th.stack([net(x[j]) for j, net in enumerate(nets)])
    th.testing.assert_close(batched(x), expected, rtol=0, atol=1e-10)


def test_shared_parameters_one_network_for_all_members():
    shared = BatchedMLP(M, IN, OUT, ARCH, share_parameters=True)
    assert all(p.shape[0] == 1 for p in shared.parameters())
    x = th.randn(1, 6, IN).expand(M, 6, IN)
    out = shared(x)
    assert out.shape == (M, 6, OUT)
    th.testing.assert_close(out[0], out[1])
    th.testing.assert_close(out[0], out[2])
    out.sum().backward()
    assert clip_grad_norm_per_member(shared, 1.0).shape == (1,)


def test_shared_parameters_with_agent_id_differ_per_member():
    shared = BatchedMLP(M, IN, OUT, ARCH, share_parameters=True, agent_id=True)
    first = [layer for layer in shared.net if isinstance(layer, BatchedLinear)][0]
    assert first.in_features == IN + M
    x = th.randn(1, 6, IN).expand(M, 6, IN)
    out = shared(x)
    assert not th.allclose(out[0], out[1])
    # Equal to the single network applied to [obs, one-hot(member)].
    ids = th.eye(M).unsqueeze(1).expand(M, 6, M)
    direct = shared.net(th.cat([x, ids], dim=-1).reshape(1, M * 6, IN + M)).reshape(M, 6, OUT)
    th.testing.assert_close(out, direct)


def test_batched_mlp_rejects_bad_arguments_and_inputs():
    with pytest.raises(ValueError, match="share_parameters"):
        BatchedMLP(M, IN, OUT, ARCH, agent_id=True)
    with pytest.raises(ValueError, match="net_arch"):
        BatchedMLP(M, IN, OUT, [64, 0])
    with pytest.raises(ValueError, match="n_members"):
        BatchedMLP(0, IN, OUT, ARCH)
    mlp = BatchedMLP(M, IN, OUT, ARCH)
    with pytest.raises(ValueError, match=r"\[3, B, 4\]"):
        mlp(th.randn(M + 1, 2, IN))
    with pytest.raises(ValueError, match=r"\[3, B, 4\]"):
        mlp(th.randn(M, 2, IN + 1))
    assert copy.deepcopy(mlp)(th.zeros(M, 1, IN)).shape == (M, 1, OUT)


@pytest.mark.parametrize("share, agent_id", [(False, False), (True, False), (True, True)])
def test_delta_through_the_first_layer_equals_the_changed_input(share, agent_id):
    mlp = BatchedMLP(M, IN, OUT, ARCH, share_parameters=share, agent_id=agent_id).double()
    x = th.randn(M, 7, IN, dtype=th.float64)
    columns = th.tensor([[1, 2], [0, 3], [2, 3]])
    delta = th.randn(M, 7, 2, dtype=th.float64, requires_grad=True)
    changed_delta = delta.detach().clone().requires_grad_(True)
    changed = x.scatter_add(2, columns.unsqueeze(1).expand(-1, 7, -1), changed_delta)
    weights = th.randn(M, 7, OUT, dtype=th.float64)
    got = mlp(x, delta, columns)
    expected = mlp(changed)
    th.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    (got * weights).sum().backward()
    (expected * weights).sum().backward()
    th.testing.assert_close(delta.grad, changed_delta.grad, rtol=0, atol=1e-12)


def test_delta_needs_its_columns_and_matching_shapes():
    mlp = BatchedMLP(M, IN, OUT, ARCH)
    x = th.randn(M, 7, IN)
    with pytest.raises(ValueError, match="give both or neither"):
        mlp(x, th.zeros(M, 7, 2))
    with pytest.raises(ValueError, match="delta_columns"):
        mlp(x, th.zeros(M, 6, 2), th.zeros(M, 2, dtype=th.int64))
    with pytest.raises(ValueError, match="delta_columns"):
        mlp(x, th.zeros(M, 7, 2), th.zeros(M, 3, dtype=th.int64))
