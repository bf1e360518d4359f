"""GateFlow's math against POT, its invariances, the gate modes and the zero-initialized identity."""

import numpy as np
import ot
import pytest
import torch

from lerobot_vla_ext.methods.gateflow import (
    GATE_MODES,
    GateFlow,
    sample_directions,
    sliced_wasserstein,
    warmup_gamma,
    wasserstein_1d,
)


def _points(*shape, seed=0, scale=1.0, shift=0.0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * scale + shift


@pytest.mark.parametrize("n, m", [(5, 5), (4, 7), (1, 3)])
def test_wasserstein_1d_is_the_exact_optimal_transport_cost(n, m):
    x, y = _points(n, seed=1).numpy(), _points(m, seed=2, shift=0.5).numpy()
    a = np.random.default_rng(0).uniform(0.1, 1, n)
    b = np.random.default_rng(1).uniform(0.1, 1, m)
    a, b = a / a.sum(), b / b.sum()
    exact = ot.emd2(a, b, ot.dist(x[:, None], y[:, None], metric="sqeuclidean"))  # LP solution
    ours = wasserstein_1d(*(torch.as_tensor(v) for v in (x, y, a, b)))
    assert ours.item() == pytest.approx(exact, rel=1e-9, abs=1e-12)


def test_equal_sizes_reduce_to_sorted_mean_squared_difference():
    x, y = _points(3, 9, seed=3), _points(3, 9, seed=4)
    weights = torch.full((3, 9), 1 / 9, dtype=torch.float64)
    expected = (x.sort(-1).values - y.sort(-1).values).square().mean(-1)
    torch.testing.assert_close(wasserstein_1d(x, y, weights, weights), expected)


@pytest.mark.parametrize("scope", ["batch", "sample"])
def test_sliced_wasserstein_matches_pot_with_the_same_projections(scope):
    x, y = _points(2, 6, 5, seed=5), _points(2, 4, 5, seed=6, shift=0.3)
    directions = sample_directions(16, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ours = sliced_wasserstein(x, y, directions, scope=scope)
    pairs = [(x.reshape(-1, 5), y.reshape(-1, 5))] if scope == "batch" else list(zip(x, y, strict=True))
    # POT returns (mean_k W_2^2)^(1/2); eq. 6's W is the squared convention.
    pot = [
        ot.sliced_wasserstein_distance(a.numpy(), b.numpy(), projections=directions.T.numpy()) ** 2 for a, b in pairs
    ]
    np.testing.assert_allclose(ours.reshape(-1).numpy(), pot, rtol=1e-6)  # POT interpolates quantiles


def test_padding_is_excluded_and_permutations_do_not_matter():
    x, y = _points(2, 6, 4, seed=7), _points(2, 6, 4, seed=8)
    directions = sample_directions(8, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 4:] = False
    garbage = x.clone()
    garbage[1, 4:] = 1e3  # padded tokens hold anything
    masked = sliced_wasserstein(garbage, y, directions, x_mask=mask, scope="sample")
    torch.testing.assert_close(masked[1], sliced_wasserstein(x[1:, :4], y[1:], directions, scope="sample")[0])
    permuted = x[:, torch.randperm(6, generator=torch.Generator().manual_seed(2))]
    torch.testing.assert_close(sliced_wasserstein(permuted, y, directions), sliced_wasserstein(x, y, directions))
    assert sliced_wasserstein(x, x, directions).item() == 0.0


def test_gate_decreases_with_the_transport_distance():
    torch.manual_seed(0)  # the block's initialization
    block = GateFlow(model_dim=8, action_dim=3, transport_dim=4, temperature=2.0, resample_directions=False)
    hidden = _points(2, 5, 8, seed=9).float()
    gates, distances = [], []
    for seed, shift in [(10, 0.0), (11, 1.0), (12, 3.0), (13, -2.0)]:
        actions = _points(2, 4, 3, seed=seed).float() + shift
        _, telemetry = block(hidden, actions, gamma=0.4)
        gates.append(telemetry["gateflow/gate_mean"].item())
        distances.append(telemetry["gateflow/wasserstein"].item())
        # W is eq. 6 between X = P_obs(H) and the broadcast mean of P_act(A), with the block's directions.
        x, y = block.p_obs(hidden), block.p_act(actions).mean(1, keepdim=True).expand(2, 5, 4)
        expected = sliced_wasserstein(x, y, block.directions)
        assert distances[-1] == pytest.approx(expected.item(), rel=1e-5)
    order = np.argsort(distances)
    assert len(set(distances)) == 4
    assert list(np.array(gates)[order]) == sorted(gates, reverse=True)  # g strictly decreasing in W
    np.testing.assert_allclose(gates, np.exp(-np.array(distances) / 2.0), rtol=1e-5)  # g = exp(-W / tau)


@pytest.mark.parametrize("mode", GATE_MODES)
@pytest.mark.parametrize("pooling", ["mean", "tokens"])
def test_zero_initialized_block_is_the_identity_and_gradients_reach_every_part(mode, pooling):
    block = GateFlow(model_dim=8, action_dim=3, transport_dim=4, gate_mode=mode, action_pooling=pooling)
    hidden = _points(2, 5, 8, seed=11).float().requires_grad_()
    actions = _points(2, 4, 3, seed=12).float()
    out, telemetry = block(hidden, actions, gamma=0.4)
    torch.testing.assert_close(out, hidden, atol=0, rtol=0)  # E's last layer is zero
    assert 0.0 <= telemetry["gateflow/gate_min"] <= telemetry["gateflow/gate_max"] <= 1.0
    if mode == "fixed":
        assert telemetry["gateflow/gate_mean"].item() == 0.5
    if mode == "off":
        return
    out.square().sum().backward()
    assert block.enhance[-1].weight.grad.abs().sum() > 0
    # Once E is non-zero, the gradient reaches P_obs and (through the gate) P_act.
    torch.nn.init.normal_(block.enhance[-1].weight, std=0.1)
    block.zero_grad()
    out, _ = block(hidden, actions, gamma=0.4)
    out.square().sum().backward()
    assert block.p_obs.weight.grad.abs().sum() > 0
    if mode == "transport":
        assert block.p_act.weight.grad.abs().sum() > 0
        assert not torch.allclose(out, hidden)


def test_per_sample_gate_and_bad_options():
    block = GateFlow(model_dim=8, action_dim=3, transport_dim=4, gate_scope="sample")
    _, telemetry = block(_points(3, 5, 8, seed=13).float(), _points(3, 4, 3, seed=14).float(), gamma=0.4)
    assert telemetry["gateflow/gate_min"] < telemetry["gateflow/gate_max"]
    for kwargs, match in [
        ({"gate_mode": "soft"}, "`gate_mode` must be one of"),
        ({"action_pooling": "max"}, "`action_pooling` must be one of"),
        ({"gate_scope": "token"}, "`gate_scope` must be one of"),
        ({"temperature": 0.0}, "`temperature` > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            GateFlow(model_dim=8, action_dim=3, **kwargs)


def test_warmup_schedules():
    assert warmup_gamma(0.4, 0, 1000, "linear") == 0.0
    assert warmup_gamma(0.4, 500, 1000, "linear") == pytest.approx(0.2)
    assert warmup_gamma(0.4, 999, 1000, "step") == 0.0
    assert warmup_gamma(0.4, 1000, 1000, "step") == 0.4
    with pytest.raises(ValueError, match="refinement_warmup_schedule"):
        warmup_gamma(0.4, 1, 10, "cosine")


@pytest.mark.parametrize("scope", ["batch", "sample"])
def test_same_support_fast_path_equals_the_general_quantile_path(scope):
    """Identical masks (the broadcast mean-pooled chunk) take the sorted-difference path of line 12."""
    torch.manual_seed(0)
    x, y = torch.randn(4, 12, 6, requires_grad=True), torch.randn(4, 12, 6)
    directions, mask = sample_directions(5, 6), torch.rand(4, 12) > 0.3
    fast = sliced_wasserstein(x, y, directions, mask, mask.clone(), scope=scope)
    x_proj, y_proj = torch.einsum("btd,kd->kbt", x, directions), torch.einsum("btd,kd->kbt", y, directions)
    weights = mask.float() / mask.sum(-1, keepdim=True)
    if scope == "batch":
        x_proj, y_proj, weights = x_proj.flatten(1), y_proj.flatten(1), (mask.flatten().float() / mask.sum())
    general = wasserstein_1d(x_proj, y_proj, weights.expand_as(x_proj), weights.expand_as(y_proj)).mean(0)
    torch.testing.assert_close(fast, general, rtol=1e-6, atol=1e-7)
    fast.sum().backward()
    assert torch.isfinite(x.grad).all() and (x.grad[~mask] == 0).all()  # pads get no gradient


def test_gate_and_enhancement_stay_float32_under_bfloat16_autocast():
    """`--accelerator.mixed_precision=bf16` runs the model under autocast: GateFlow's projections, sliced-W
    einsums and sort still compute in float32 (bit for bit the result without autocast)."""
    torch.manual_seed(0)
    block = GateFlow(model_dim=16, action_dim=3, transport_dim=8, temperature=2.0, resample_directions=False)
    hidden, actions = _points(2, 6, 16, seed=1).float(), _points(2, 4, 3, seed=2).float()
    plain, reference = block(hidden, actions, gamma=0.4)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        mixed, telemetry = block(hidden, actions, gamma=0.4)
    assert mixed.dtype == torch.float32
    assert telemetry["gateflow/wasserstein"].item() == reference["gateflow/wasserstein"].item()
    assert torch.equal(mixed, plain)


def test_the_authors_batch_mean_action_side_is_one_vector_for_the_whole_batch():
    """`batch_mean` (Being-H's MPG on a packed batch): the chunks are averaged over the batch, so which sample
    holds which chunk does not change a sample's W; Algorithm 1's per-sample mean does (per-sample gates; a
    batch-scope W sorts all points together, where both are invariant)."""
    torch.manual_seed(0)
    x, actions = torch.randn(3, 6, 8), torch.randn(3, 5, 4)
    swapped = actions[[2, 0, 1]]
    for pooling, invariant in (("batch_mean", True), ("mean", False)):
        torch.manual_seed(1)
        gateflow = GateFlow(model_dim=8, action_dim=4, transport_dim=8, action_pooling=pooling, gate_scope="sample")
        directions = gateflow.draw_directions()
        w = gateflow.transport_distance(x, actions, None, None, directions)
        w_swapped = gateflow.transport_distance(x, swapped, None, None, directions)
        assert torch.allclose(w, w_swapped, atol=1e-6) == invariant, pooling


def test_the_authors_layer_norm_makes_w_independent_of_the_tokens_scale():
    torch.manual_seed(0)
    x, actions = torch.randn(2, 6, 8), torch.randn(2, 5, 4)
    for norm, invariant in (("layer_norm", True), ("none", False)):
        torch.manual_seed(1)
        gateflow = GateFlow(model_dim=8, action_dim=4, transport_dim=8, transport_norm=norm)
        directions = gateflow.draw_directions()
        w, w_scaled = (gateflow.transport_distance(s * x, actions, None, None, directions) for s in (1.0, 10.0))
        assert torch.allclose(w, w_scaled, rtol=1e-4) == invariant, norm


def test_e_initialization_and_depth():
    zero, default = GateFlow(model_dim=8, action_dim=4), GateFlow(model_dim=8, action_dim=4, enhance_init="default")
    assert not zero.enhance[-1].weight.any() and default.enhance[-1].weight.abs().sum() > 0
    one = GateFlow(model_dim=8, action_dim=4, transport_dim=16, enhance_layers=1)
    assert len(one.enhance) == 1 and one.enhance[0].weight.shape == (8, 16)  # transport width -> model width
    with pytest.raises(ValueError, match="`enhance_layers` must be one of"):
        GateFlow(model_dim=8, action_dim=4, enhance_layers=3)
