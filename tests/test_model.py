"""SFMambaNet: the scan against its sequential definition, block invariants, estimators on exact data, variants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sfmcli.model import VARIANTS, SFMambaConfig, SFMambaNet, kernels, variant_config
from sfmcli.model.eight_point import (
    project_to_essential,
    symmetric_epipolar_distance,
    symmetric_transfer_error,
    weighted_dlt_homography,
    weighted_eight_point,
)
from sfmcli.model.layers import batch_norm_last, gather_neighbors, softmax
from sfmcli.model.lgc import LGC, knn_indices
from sfmcli.model.lsga import SGEA, cluster_order, permute, unpermute
from sfmcli.model.sigm import FrequencyGate
from sfmcli.model.ssm import MambaLayer, scan_backend, selective_scan_chunked, selective_scan_reference


def _scan_inputs(batch, length, d, s, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, length, d, generator=g, dtype=dtype)
    delta = torch.rand(batch, length, d, generator=g, dtype=dtype) * 0.5
    A = -torch.rand(d, s, generator=g, dtype=dtype) * 4
    B = torch.randn(batch, length, s, generator=g, dtype=dtype)
    C = torch.randn(batch, length, s, generator=g, dtype=dtype)
    D = torch.randn(d, generator=g, dtype=dtype)
    return u, delta, A, B, C, D


@pytest.mark.parametrize("length", [1, 5, 64, 257, 1000])
def test_chunked_scan_matches_sequential_reference(length):
    args = _scan_inputs(2, length, 12, 8, dtype=torch.float32)
    ref = selective_scan_reference(*args)
    out = selective_scan_chunked(*args)
    assert out.shape == ref.shape == (2, length, 12)
    assert torch.allclose(out, ref, atol=1e-5, rtol=1e-5), (out - ref).abs().max()


def test_chunked_scan_per_batch_parameters_and_gradients():
    u, delta, A, B, C, D = _scan_inputs(2, 50, 6, 4)
    A2 = torch.stack([A, 0.5 * A])
    D2 = torch.stack([D, -D])
    out = selective_scan_chunked(u, delta, A2, B, C, D2, chunk=7)
    for b in range(2):
        ref = selective_scan_reference(u[b:b + 1], delta[b:b + 1], A2[b], B[b:b + 1], C[b:b + 1], D2[b])
        assert torch.allclose(out[b:b + 1], ref, atol=1e-10)
    # gradients of the chunked scan equal those of the reference
    leaves = [t.clone().requires_grad_() for t in (u, delta, A, B, C, D)]
    selective_scan_chunked(*leaves, chunk=9).sum().backward()
    grads = [t.grad.clone() for t in leaves]
    leaves_ref = [t.clone().requires_grad_() for t in (u, delta, A, B, C, D)]
    selective_scan_reference(*leaves_ref).sum().backward()
    for g, t in zip(grads, leaves_ref, strict=True):
        assert torch.allclose(g, t.grad, atol=1e-8)


needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba is not installed")


@needs_numba
@pytest.mark.parametrize("length", [1, 63, 64, 65, 300])
@pytest.mark.parametrize("per_batch", [False, True])
def test_numba_scan_matches_reference_with_gradients(length, per_batch):
    """The compiled CPU kernels (float32) against the float64 sequential reference, outputs and all six
    gradients, across chunk borders (CHUNK = 64), with shared or per-batch A and D."""
    u, delta, A, B, C, D = _scan_inputs(3, length, 70, 16, seed=length)
    if per_batch:
        A, D = torch.stack([A, 0.5 * A, 2 * A]), torch.stack([D, -D, 0.1 * D])
    leaves64 = [t.clone().requires_grad_() for t in (u, delta, A, B, C, D)]
    if per_batch:
        ref = torch.cat([selective_scan_reference(leaves64[0][b:b + 1], leaves64[1][b:b + 1], leaves64[2][b],
                                                  leaves64[3][b:b + 1], leaves64[4][b:b + 1], leaves64[5][b])
                         for b in range(3)])
    else:
        ref = selective_scan_reference(*leaves64)
    weight = torch.randn(ref.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    (ref * weight).sum().backward()
    leaves32 = [t.detach().float().requires_grad_() for t in (u, delta, A, B, C, D)]
    out = kernels.selective_scan_numba(*leaves32)
    (out * weight.float()).sum().backward()
    assert torch.allclose(out.double(), ref, atol=1e-5, rtol=1e-5), (out.double() - ref).abs().max()
    for name, a, r in zip("u delta A B C D".split(), leaves32, leaves64, strict=True):
        scale = r.grad.abs().max().item() + 1e-12
        assert (a.grad.double() - r.grad).abs().max().item() / scale < 1e-5, name


@needs_numba
@pytest.mark.parametrize("directions", [1, 2])
def test_fused_mamba_inference_equals_the_differentiable_layer(directions):
    """Without autograd the Mamba layer runs its convolution + SiLU and its scan + gate as compiled passes; they
    must give what the differentiable PyTorch ops and the plain scan give, the kernels one by one and the layer."""
    torch.manual_seed(0)
    layer = MambaLayer(24, 8, directions=directions).eval()
    with torch.no_grad():
        layer.conv.weight.normal_()
        layer.conv.bias.normal_()
    x = torch.randn(3, 70, 24)
    d = layer.d_inner
    xz = torch.randn(directions, 3, 70, 2 * d)
    weight, bias = layer.conv.weight.view(directions, d, -1), layer.conv.bias.view(directions, d)
    ref_u = F.silu(layer._causal_conv(xz[..., :d]))
    assert torch.allclose(kernels.conv_silu(xz, weight, bias), ref_u, atol=1e-5)
    u, delta, A, B, C, D = _scan_inputs(3, 70, d, 8, seed=2)
    u, delta, A, B, C, D = (t.float() for t in (u, delta, A, B, C, D))
    gate = torch.randn(3, 70, 2 * d)
    ref_y = kernels.selective_scan_numba(u, delta, A, B, C, D) * F.silu(gate[..., d:])
    assert torch.allclose(kernels.gated_scan_numba(u, delta, A, B, C, D, gate), ref_y, atol=1e-5)
    ref = layer(x)
    with torch.no_grad():
        out = layer(x)
    assert ref.requires_grad and torch.allclose(out, ref, atol=1e-5)


@needs_numba
@pytest.mark.parametrize("gated", [False, True])
def test_numba_scan_output_does_not_depend_on_the_channel_block(gated):
    """Every block size (channels per job, including a ragged last block) gives the same bits, and the reference."""
    u, delta, A, B, C, D = (t.float() for t in _scan_inputs(2, 90, 200, 8, seed=3))
    gate = torch.randn(2, 90, 400) if gated else None
    arrays = kernels._as_arrays(u, delta, A, B, C, D)
    no_save = np.empty((0, 0, 0, 0), np.float32)
    outs = []
    for block in (16, 64, 256):
        y = np.empty((2, 90, 200), np.float32)
        kernels._forward(*arrays, block, kernels.CHUNK, y, no_save, gate.numpy() if gated else kernels._NO_GATE)
        outs.append(y)
    assert all(np.array_equal(outs[0], y) for y in outs[1:])
    ref = selective_scan_reference(u.double(), delta.double(), A.double(), B.double(), C.double(), D.double())
    if gated:
        ref = ref * F.silu(gate[..., 200:].double())
    assert np.allclose(outs[0], ref.numpy(), atol=1e-4)


@needs_numba
def test_numba_scan_is_the_cpu_default_and_can_be_switched_off(monkeypatch):
    x32 = torch.zeros(1, 4, 2)
    assert scan_backend(x32) == "numba"
    assert scan_backend(x32.double()) == "torch"
    monkeypatch.setenv("SFMCLI_SCAN", "torch")
    assert scan_backend(x32) == "torch"


def test_bidirectional_layer_equals_two_unidirectional_ones():
    torch.manual_seed(0)
    bi = MambaLayer(16, 4, directions=2).double()
    x = torch.randn(2, 30, 16, dtype=torch.float64)
    fwd, bwd = MambaLayer(16, 4).double(), MambaLayer(16, 4).double()
    d = bi.d_inner
    with torch.no_grad():
        for k, uni in enumerate((fwd, bwd)):
            for name in ("in_proj", "x_proj", "dt_proj", "out_proj"):
                getattr(uni, name)[0].load_state_dict(getattr(bi, name)[k].state_dict())
            uni.conv.weight.copy_(bi.conv.weight[k * d:(k + 1) * d])
            uni.conv.bias.copy_(bi.conv.bias[k * d:(k + 1) * d])
            uni.A_log.copy_(bi.A_log[k * d:(k + 1) * d])
            uni.D.copy_(bi.D[k * d:(k + 1) * d])
    expected = fwd(x) + bwd(x.flip(1)).flip(1)
    assert torch.allclose(bi(x), expected, atol=1e-10)


def reference_mamba(layer: MambaLayer, x: torch.Tensor) -> torch.Tensor:
    """One direction of Gu & Dao's Mamba block written plainly: in-projection, Conv1d on the transposed sequence,
    SiLU, (delta, B, C) projections, the sequential reference scan, gate, out-projection."""
    d, width = layer.d_inner, layer.conv.kernel_size[0]
    xz = layer.in_proj[0](x)
    u = F.conv1d(xz[..., :d].transpose(1, 2), layer.conv.weight, layer.conv.bias, padding=width - 1, groups=d)
    u = F.silu(u[..., : x.shape[1]].transpose(1, 2))
    dt, B, C = layer.x_proj[0](u).split([layer.dt_rank, layer.d_state, layer.d_state], -1)
    y = selective_scan_reference(u, F.softplus(layer.dt_proj[0](dt)), -torch.exp(layer.A_log), B, C, layer.D)
    return layer.out_proj[0](y * F.silu(xz[..., d:]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mamba_layer_equals_the_plain_reference_with_gradients(dtype):
    torch.manual_seed(0)
    layer = MambaLayer(16, 4).to(dtype)
    with torch.no_grad():
        layer.conv.bias.normal_()
    x = torch.randn(3, 37, 16, dtype=dtype, requires_grad=True)
    y, ref = layer(x), reference_mamba(layer, x)
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    assert torch.allclose(y, ref, atol=tol)
    g = torch.randn_like(y)
    grads = torch.autograd.grad((y * g).sum(), [x, layer.conv.weight, layer.in_proj[0].weight])
    grads_ref = torch.autograd.grad((ref * g).sum(), [x, layer.conv.weight, layer.in_proj[0].weight])
    for a, b in zip(grads, grads_ref, strict=True):
        assert torch.allclose(a, b, atol=100 * tol)


def test_mamba_layer_is_causal():
    torch.manual_seed(0)
    layer = MambaLayer(8, 4).eval()
    x = torch.randn(1, 40, 8)
    y = layer(x)
    x2 = x.clone()
    x2[:, 25:] += torch.randn(1, 15, 8)
    y2 = layer(x2)
    assert torch.allclose(y[:, :25], y2[:, :25], atol=1e-6)
    assert not torch.allclose(y[:, 25:], y2[:, 25:], atol=1e-3)


def test_knn_excludes_self_and_finds_nearest():
    f = torch.tensor([[[0.0], [1.0], [1.1], [5.0], [5.2]]])
    idx = knn_indices(f, 1)[0, :, 0].tolist()
    assert idx == [1, 2, 1, 4, 3]
    assert knn_indices(torch.randn(1, 4, 3), 18).shape == (1, 4, 3)  # k capped at N - 1


@needs_numba
def test_compiled_knn_selects_the_same_neighbours_as_topk():
    f = torch.randn(2, 700, 32, generator=torch.Generator().manual_seed(3))
    dist = torch.cdist(f, f)
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    ref = dist.topk(18, dim=-1, largest=False).indices
    out = kernels.knn_smallest(f, 18)
    assert torch.equal(out, ref)  # both ascending by distance; random features have no ties


@needs_numba
def test_compiled_neighbour_min_equals_the_gathered_min():
    g = torch.Generator().manual_seed(4)
    x, idx = torch.randn(2, 300, 24, generator=g), torch.randint(0, 300, (2, 300, 7), generator=g)
    assert torch.equal(kernels.neighbor_min(x, idx), gather_neighbors(x, idx).amin(2))


@needs_numba
def test_compiled_neighbour_min_passes_the_gradient_to_the_minimum():
    g = torch.Generator().manual_seed(14)
    x = torch.randn(2, 120, 16, generator=g, requires_grad=True)
    idx = torch.randint(0, 120, (2, 120, 5), generator=g)
    w = torch.randn(2, 120, 16, generator=g)
    (grad,) = torch.autograd.grad((kernels.neighbor_min(x, idx) * w).sum(), x)
    (ref,) = torch.autograd.grad((gather_neighbors(x, idx).amin(2) * w).sum(), x)
    assert torch.allclose(grad, ref, atol=1e-6)


def _relative_errors(got, want) -> list[float]:
    """max |a - b| / max |b| per pair of gradient tensors, for those whose reference is not zero to rounding."""
    return [float((a - b).abs().max() / b.abs().max()) for a, b in zip(got, want, strict=True) if b.abs().max() > 1e-3]


def test_lgc_in_training_equals_the_batchnorm_over_the_formed_edges():
    torch.manual_seed(15)
    lgc, ref = LGC(4, 32, 6, 1).train(), LGC(4, 32, 6, 1).train()
    ref.load_state_dict(lgc.state_dict())
    x = torch.randn(3, 200, 4, requires_grad=True)
    out, idx = lgc(x)
    f_r = ref.resnet(ref.embed(x))  # the direct reference: BatchNorm1d over the B N k edge vectors, then the max
    edges = ref.edge_center(f_r)[:, :, None, :] - gather_neighbors(ref.edge_neighbor(f_r), idx)
    edge = torch.relu(batch_norm_last(ref.edge_bn, edges)).amax(2)
    want = torch.relu(batch_norm_last(ref.fuse_bn, ref.fuse(edge))) + f_r
    assert (out - want).abs().max() < 1e-4
    w = torch.randn_like(out)
    got_grads = torch.autograd.grad((out * w).sum(), [x, *lgc.parameters()])
    want_grads = torch.autograd.grad((want * w).sum(), [x, *ref.parameters()])
    assert max(_relative_errors(got_grads, want_grads)) < 1e-4
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        assert torch.allclose(getattr(lgc.edge_bn, name), getattr(ref.edge_bn, name), atol=1e-6)


@needs_numba
def test_compiled_attention_in_training_equals_pytorch_with_its_gradients(monkeypatch):
    torch.manual_seed(16)
    sgea = SGEA(32, 16, 1.0)
    f = torch.randn(2, 150, 32, requires_grad=True)
    coords = torch.randn(2, 150, 4)
    idx = torch.stack([torch.stack([torch.randperm(150)[:8] for _ in range(150)]) for _ in range(2)])
    got = sgea(f, coords, idx)
    w = torch.randn_like(got)
    got_grads = torch.autograd.grad((got * w).sum(), [f, *sgea.parameters()])
    monkeypatch.setattr(kernels, "usable", lambda t: False)  # the PyTorch path: gathers and batched products
    want = sgea(f, coords, idx)
    want_grads = torch.autograd.grad((want * w).sum(), [f, *sgea.parameters()])
    assert (got - want).abs().max() < 1e-5
    assert max(_relative_errors(got_grads, want_grads)) < 1e-5


@needs_numba
def test_compiled_fourier_edges_equal_sin_and_cos_of_the_phase_differences():
    g = torch.Generator().manual_seed(5)
    phase = (torch.rand(2, 200, 16, generator=g) - 0.5) * 60  # SGEA's phases reach tens of radians
    idx = torch.randint(0, 200, (2, 200, 9), generator=g)
    diff = gather_neighbors(phase, idx)[:, 50:130] - phase[:, 50:130, None]
    ref = torch.cat([diff.sin(), diff.cos()], -1)
    out = kernels.fourier_edges(phase.sin(), phase.cos(), idx, slice(50, 130))
    assert out.shape == ref.shape and (out - ref).abs().max() < 2e-5


@needs_numba
def test_compiled_attention_equals_the_softmax_of_the_direct_products():
    g = torch.Generator().manual_seed(6)
    b, n, k, d = 2, 150, 8, 32
    f, q, q_h = (torch.randn(b, n, d, generator=g) for _ in range(3))
    q_h[0, 3] *= 1e3  # saturated rows: weights below float32's smallest normal are zero, as in the PyTorch path
    idx = torch.randint(0, n, (b, n, k), generator=g)
    rows = slice(40, 110)
    h = torch.randn(b, 70, k, d, generator=g)
    f_n = gather_neighbors(f, idx)[:, rows]
    attn = softmax((f_n * q[:, rows, None]).sum(-1) + (h * q_h[:, rows, None]).sum(-1), -1)
    agg_f, agg_h = torch.zeros(b, n, d), torch.zeros(b, n, d)
    kernels.attend(f, h, idx, q, q_h, rows, agg_f, agg_h)
    assert torch.allclose(agg_f[:, rows], (attn[..., None] * f_n).sum(2), atol=1e-5)
    assert torch.allclose(agg_h[:, rows], (attn[..., None] * h).sum(2), atol=1e-5)
    assert agg_f[:, :40].abs().sum() == 0 and agg_f[:, 110:].abs().sum() == 0  # other rows untouched


@pytest.mark.parametrize("compiled", [True, False])
def test_lgc_inference_fold_equals_the_explicit_edge_features(compiled, monkeypatch):
    """In eval mode LGC takes max_k relu(BN(c - n_k)) as relu(a c - min_k(a n_k) + b), with the compiled minimum or
    PyTorch's; it must equal the explicit per-edge computation, with BatchNorm scales of both signs."""
    from sfmcli.model.layers import batch_norm_last
    from sfmcli.model.lgc import LGC

    if compiled and not kernels.available():
        pytest.skip("numba is not installed")
    if not compiled:
        monkeypatch.setattr(kernels, "usable", lambda t: False)
    torch.manual_seed(0)
    lgc = LGC(5, 32, 6, 2)
    for _ in range(3):
        lgc(torch.randn(2, 200, 5))  # training mode: running statistics move away from their defaults
    lgc.eval()
    with torch.no_grad():
        lgc.edge_bn.weight.copy_(torch.randn(32))
        x = torch.randn(2, 200, 5)
        out, idx = lgc(x)
        f_r = lgc.resnet(lgc.embed(x))
        edge = lgc.edge_center(f_r)[:, :, None] - gather_neighbors(lgc.edge_neighbor(f_r), idx)
        edge = torch.relu(batch_norm_last(lgc.edge_bn, edge)).amax(2)
        ref = torch.relu(batch_norm_last(lgc.fuse_bn, lgc.fuse(edge))) + f_r
    assert (lgc.edge_bn.weight < 0).any() and (lgc.edge_bn.weight > 0).any()
    assert torch.allclose(out, ref, atol=1e-5)


@pytest.mark.parametrize("compiled", [True, False])
def test_sgea_blocked_inference_equals_the_differentiable_path(compiled, monkeypatch):
    """Without autograd SGEA works through blocks of points, with the compiled kernels or (without numba) in-place
    PyTorch edge layers; either must give what the differentiable one-block path gives, for N below, at and above
    the block size."""
    from sfmcli.model.lsga import POINT_BLOCK, SGEA

    if compiled and not kernels.available():
        pytest.skip("numba is not installed")
    if not compiled:
        monkeypatch.setattr(kernels, "usable", lambda t: False)
    torch.manual_seed(0)
    sgea = SGEA(32, 16, 1.0).eval()
    for n in (40, POINT_BLOCK, 2 * POINT_BLOCK + 37):
        f, c = torch.randn(2, n, 32), torch.rand(2, n, 4) - 0.5
        idx = torch.randint(0, n, (2, n, 7))
        ref = sgea(f, c, idx)
        with torch.no_grad():
            out = sgea(f, c, idx)
        assert ref.requires_grad and out.shape == ref.shape
        assert torch.allclose(out, ref, atol=1e-5)


def test_cluster_permutation_round_trip_and_grouping():
    s = torch.randn(2, 50, 7)
    f = torch.randn(2, 50, 3)
    pooled = s - torch.logsumexp(s, 1, keepdim=True)  # log of DiffPool's weights (softmax over the points)
    for by, assignment in (("logits", s), ("assignment", pooled)):
        perm = cluster_order(s, by)
        assert torch.equal(unpermute(permute(f, perm), perm), f)
        slots = assignment.argmax(-1).gather(1, perm)
        assert bool((slots[:, 1:] >= slots[:, :-1]).all())  # grouped by cluster slot
    with pytest.raises(ValueError):
        cluster_order(s, "other")


def test_legacy_checkpoint_configs_keep_their_behaviour():
    legacy = SFMambaConfig.from_dict({k: v for k, v in SFMambaConfig().to_dict().items()
                                      if k not in ("cluster_order", "detach_weights")})
    assert legacy.cluster_order == "logits" and legacy.detach_weights is False
    assert legacy.architecture() == SFMambaConfig().architecture() and legacy != SFMambaConfig()


def test_detached_weights_keep_stage_two_losses_out_of_stage_one():
    x = torch.randn(1, 64, 4, generator=torch.Generator().manual_seed(0))
    grads = {}
    for detach in (True, False):
        torch.manual_seed(0)
        model = SFMambaNet(SFMambaConfig(dim=16, fourier_dim=8, num_clusters=8, knn=4, detach_weights=detach))
        out = model({"x": x})
        out["logits"][1].sum().backward()  # a stage-2 loss alone
        grads[detach] = sum(float(p.grad.abs().sum()) for p in model.stages[0].parameters() if p.grad is not None)
    assert grads[True] == 0.0 and grads[False] > 0.0


def test_frequency_gate_identity_at_init_and_length_interpolation():
    gate = FrequencyGate(5, 17)
    for length in (3, 32, 101):
        x = torch.randn(2, length, 5)
        assert torch.allclose(gate(x), x, atol=1e-5)
    with torch.no_grad():
        gate.weight[..., 0] = torch.linspace(1, 0, 17)[:, None]  # low-pass
    x = torch.randn(1, 64, 5)
    spec_in = torch.fft.rfft(x, dim=1).abs()
    spec_out = torch.fft.rfft(gate(x), dim=1).abs()
    assert torch.allclose(spec_out[:, 0], spec_in[:, 0], atol=1e-4)
    assert bool((spec_out[:, -1] < 1e-3).all())


def _two_view(n=100, seed=0):
    rng = np.random.default_rng(seed)
    angle = 0.2
    R = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    t = np.array([1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(3, 6, n)]
    X1 = X @ R.T + t
    x = np.c_[X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    return torch.tensor(x, dtype=torch.float64)[None], torch.tensor(E / np.linalg.norm(E))[None]


def test_weighted_eight_point_recovers_E_and_ignores_zero_weight_outliers():
    x, E_gt = _two_view()
    w = torch.ones(1, 100, dtype=torch.float64)
    x_bad = x.clone()
    x_bad[0, :40, 2:] = torch.rand(40, 2, dtype=torch.float64)  # 40 outliers
    w[0, :40] = 0
    E = weighted_eight_point(x_bad, w)
    E = E * torch.sign((E * E_gt).sum())
    assert torch.allclose(E, E_gt, atol=1e-6)
    assert symmetric_epipolar_distance(x, project_to_essential(E)).max() < 1e-10


def test_weighted_dlt_homography_exact():
    rng = np.random.default_rng(1)
    H = np.array([[1.1, 0.05, 0.1], [-0.03, 0.95, -0.05], [0.02, 0.01, 1.0]])
    p = rng.uniform(-1, 1, (50, 2))
    q = np.c_[p, np.ones(50)] @ H.T
    x = torch.tensor(np.c_[p, q[:, :2] / q[:, 2:]])[None]
    H_est = weighted_dlt_homography(x, torch.ones(1, 50, dtype=torch.float64))[0].numpy()
    H_est = H_est / H_est[2, 2]
    assert np.allclose(H_est, H, atol=1e-8)
    assert float(symmetric_transfer_error(x, torch.tensor(H)[None]).max()) < 1e-12


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_runs_and_has_the_documented_outputs(variant):
    torch.manual_seed(0)
    cfg = variant_config(variant, dim=32, num_clusters=16, knn=6)
    model = SFMambaNet(cfg).eval()
    x = torch.randn(2, 120, 4) * 0.3
    with torch.no_grad():
        out = model({"x": x})
    assert [t.shape for t in out["logits"]] == [(2, 120), (2, 60)]
    assert [t.shape for t in out["indices"]] == [(2, 60), (2, 30)]
    assert out["E"].shape == (2, 3, 3) and out["residual"].shape == (2, 120)
    assert out["prob"].shape == (2, 120) and bool(((out["prob"] >= 0) & (out["prob"] <= 1)).all())
    # the second stage's kept set is a subset of the first's
    for b in range(2):
        assert set(out["indices"][1][b].tolist()) <= set(out["indices"][0][b].tolist())


def test_variant_components_and_paper_defaults():
    cfg = SFMambaConfig()
    assert (cfg.dim, cfg.fourier_dim, cfg.num_clusters, cfg.knn, cfg.d_state_lsga, cfg.d_state_sigm) == \
        (128, 64, 256, 18, 8, 16)
    full, base = SFMambaNet(variant_config("full")), SFMambaNet(variant_config("baseline"))
    assert full.stages[0].lsga is not None and full.stages[0].sigm is not None and full.stages[0].mamba is None
    assert base.stages[0].lsga is None and base.stages[0].sigm is None and base.stages[0].mamba is None
    n_full = sum(p.numel() for p in full.parameters())
    assert 1.5e6 < n_full < 3.0e6  # paper: 2.01 M


def test_model_output_is_permutation_equivariant_in_eval_mode():
    torch.manual_seed(0)
    model = SFMambaNet(variant_config("baseline", dim=32, knn=6)).eval()
    x = torch.randn(1, 80, 4) * 0.3
    perm = torch.randperm(80)
    with torch.no_grad():
        a = model({"x": x})["logits"][0]
        b = model({"x": x[:, perm]})["logits"][0]
    assert torch.allclose(a[:, perm], b, atol=1e-4)


def test_softmax_flushes_denormal_probabilities_and_keeps_the_rest():
    x = torch.tensor([[0.0, -50.0, -90.0, -95.0, -200.0]], requires_grad=True)
    p = softmax(x, -1)
    ref = torch.softmax(x, -1)
    tiny = torch.finfo(torch.float32).tiny
    assert bool(((p == 0) | (p >= tiny)).all()) and bool((ref[ref > 0] < tiny).any())  # the reference has some
    torch.testing.assert_close(p[ref >= tiny], ref[ref >= tiny], rtol=0, atol=0)
    assert bool((p[ref < tiny] == 0).all())
    p[0, 0].backward()
    assert torch.isfinite(x.grad).all()
