"""DAE and MotionMAE: shapes, causality, keypoint symmetry, validity, masking, ablations."""

import dataclasses

import pytest
import torch

from drp_envs.atomic import TokenSpec
from drp_models.config import DAEConfig, get_preset
from drp_models.dae import DualAttentionEncoder
from drp_models.mae import MotionMAE, mae_loss, random_token_mask

SMALL = get_preset("small").dae
B, T, K, P = 2, 5, SMALL.num_points, SMALL.patch_size


def _batch(seed: int = 0, b: int = B, t: int = T, k: int = K) -> dict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, t, k, generator=g) > 0.3
    mask[:, 0] = 0.0  # reset step: no previous frame, no valid atomic action
    return {
        "atomic_flow": torch.randn(b, t, k, P, P, 2, generator=g),
        "atomic_coords": torch.rand(b, t, k, 2, generator=g),
        "atomic_mask": mask,
    }


def _encoder(cfg: DAEConfig = SMALL) -> DualAttentionEncoder:
    torch.manual_seed(0)
    return DualAttentionEncoder(cfg).eval()


def _run(enc: DualAttentionEncoder, batch: dict, visible=None):
    return enc(batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"], visible)


def test_shapes_small_forward_and_paper_instantiation():
    out = _run(_encoder(), _batch())
    assert out.mat.shape == (B, T, SMALL.dim)
    assert out.tokens.shape == (B, T, K, SMALL.dim)
    paper = get_preset("paper").dae
    assert (paper.num_points, paper.patch_size, paper.depth, paper.mask_ratio) == (16, 16, 6, 0.5)
    mae = MotionMAE(paper)
    assert len(mae.encoder.blocks) == 6
    assert mae.encoder.patch_proj.in_features == 16 * 16 * 2
    assert sum(p.numel() for p in mae.parameters()) > 1_000_000


@pytest.mark.parametrize("switch", [{}, {"use_inter": False}, {"use_intra": False},
                                    {"use_temp_emb": False}, {"depth": 1}])
def test_aggregate_only_gives_the_full_forwards_mat(switch):
    """tokens=False computes the last block for [MAT] alone: the same a^agg, with gradients
    reaching the same parameters, in clips cut into segments as fine-tuning cuts them."""
    enc = _encoder(dataclasses.replace(SMALL, **switch)).double()  # no float32 rounding noise
    batch = _batch(seed=3, t=12)
    positions = (torch.arange(12) % 5).expand(B, 12)
    segments = (torch.arange(12) // 5).expand(B, 12)
    args = (batch["atomic_flow"].double(), batch["atomic_coords"].double(),
            batch["atomic_mask"])
    full = enc(*args, positions=positions, segments=segments)
    agg = enc(*args, positions=positions, segments=segments, tokens=False)
    assert agg.tokens is None
    torch.testing.assert_close(agg.mat, full.mat, atol=1e-10, rtol=1e-10)
    grads = []
    for out in (full, agg):
        enc.zero_grad()
        out.mat.square().sum().backward()
        grads.append({n: p.grad.clone() for n, p in enc.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, atol=1e-9, rtol=1e-9, msg=name)


def test_causal_in_time():
    enc = _encoder()
    batch = _batch()
    base = _run(enc, batch)
    changed = {k: v.clone() for k, v in batch.items()}
    t = 2
    changed["atomic_flow"][:, t + 1:] += 5.0
    changed["atomic_coords"][:, t + 1:] = torch.rand_like(changed["atomic_coords"][:, t + 1:])
    changed["atomic_mask"][:, t + 1:] = 1.0
    out = _run(enc, changed)
    assert torch.allclose(out.mat[:, : t + 1], base.mat[:, : t + 1], atol=1e-5)
    assert torch.allclose(out.tokens[:, : t + 1], base.tokens[:, : t + 1], atol=1e-5)
    assert not torch.allclose(out.mat[:, t + 1:], base.mat[:, t + 1:], atol=1e-3)


def test_flow_scale_divides_the_patches_and_the_mae_targets():
    """flow_scale s: the encoder and the MAE read flow / s (the scale is folded into the
    content embedding's weight), so s and flow * s give the outputs of 1 and flow."""
    cfg = dataclasses.replace(SMALL, flow_scale=4.0)
    batch = _batch(seed=6)
    scaled = {**batch, "atomic_flow": batch["atomic_flow"] * 4.0}
    torch.manual_seed(0)
    mae = MotionMAE(cfg)
    torch.manual_seed(0)
    ref = MotionMAE(SMALL)
    a, b = _run(mae.encoder.eval(), scaled), _run(ref.encoder.eval(), batch)
    torch.testing.assert_close(a.mat, b.mat)
    torch.testing.assert_close(a.tokens, b.tokens)
    loss = mae.loss(scaled, torch.Generator().manual_seed(1))[0]
    torch.testing.assert_close(loss, ref.loss(batch, torch.Generator().manual_seed(1))[0])


def test_keypoint_permutation_symmetry():
    enc = _encoder()
    batch = _batch()
    perm = torch.randperm(K, generator=torch.Generator().manual_seed(3))
    permuted = {k: v[:, :, perm] for k, v in batch.items()}
    base, out = _run(enc, batch), _run(enc, permuted)
    assert torch.allclose(out.mat, base.mat, atol=1e-5)
    assert torch.allclose(out.tokens, base.tokens[:, :, perm], atol=1e-5)


def test_invalid_and_hidden_tokens_change_nothing():
    enc = _encoder()
    batch = _batch()
    visible = torch.rand(B, T, K, generator=torch.Generator().manual_seed(5)) > 0.4
    base = _run(enc, batch, visible)
    hidden = (batch["atomic_mask"] < 0.5) | ~visible
    changed = {k: v.clone() for k, v in batch.items()}
    changed["atomic_flow"][hidden] = float("nan")  # garbage where invalid or hidden
    changed["atomic_coords"][hidden] = 123.0
    out = _run(enc, changed, visible)
    assert torch.equal(out.mat, base.mat)
    assert torch.equal(out.tokens, base.tokens)
    assert torch.all(out.tokens[hidden] == 0)


def test_no_nan_with_all_invalid_frames():
    torch.manual_seed(0)
    mae = MotionMAE(SMALL)
    batch = _batch()
    batch["atomic_mask"][0] = 0.0  # a whole clip with no valid keypoint
    batch["atomic_mask"][1, 2] = 0.0  # one empty frame in the other
    out = _run(mae.encoder, batch)
    assert torch.isfinite(out.mat).all() and torch.isfinite(out.tokens).all()
    loss, metrics = mae.loss(batch, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in mae.parameters() if p.grad is not None)
    empty = {k: torch.zeros_like(v) for k, v in batch.items()}
    loss, metrics = mae.loss(empty, torch.Generator().manual_seed(0))
    assert loss.item() == 0.0 and metrics["mae_masked"] == 0.0


def test_mae_loss_hand_case():
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0], [3.0, 3.0]]])  # [1, 3 patches, 2]
    target = torch.tensor([[[0.0, 0.0], [5.0, 5.0], [1.0, 1.0]]])
    masked = torch.tensor([[True, False, True]])
    # ||(1,2)||^2 = 5 and ||(2,2)||^2 = 8 over the 2 masked patches
    assert mae_loss(pred, target, masked).item() == pytest.approx((5.0 + 8.0) / 2)
    other = target.clone()
    other[0, 1] = -100.0  # an unmasked patch's target does not count
    assert mae_loss(pred, other, masked).item() == pytest.approx(6.5)
    assert mae_loss(pred, target, torch.zeros_like(masked)).item() == 0.0
    assert mae_loss(pred[masked], target[masked]).item() == pytest.approx(6.5)  # gathered
    with pytest.raises(ValueError, match="masked"):
        mae_loss(pred, target, torch.ones(2, 3, dtype=torch.bool))


def test_mae_loss_gradients_match_the_squared_error_formula_in_each_dtype():
    """The fused sum of Eq. 5: value and gradients of both inputs as the plain formula in
    float64; a bf16 prediction against float32 targets is scored in float32 and its gradient
    comes back in bf16."""
    torch.manual_seed(0)
    pred = torch.randn(7, 4, 4, 2, dtype=torch.float64, requires_grad=True)
    target = torch.randn(7, 4, 4, 2, dtype=torch.float64, requires_grad=True)
    weight = torch.rand((), dtype=torch.float64) + 0.5
    loss = mae_loss(pred, target)
    got = torch.autograd.grad(weight * loss, (pred, target))
    reference = (pred - target).square().sum() / 7
    want = torch.autograd.grad(weight * reference, (pred, target))
    torch.testing.assert_close(loss, reference, atol=1e-12, rtol=1e-12)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, atol=1e-12, rtol=1e-12)
    low = pred.detach().to(torch.bfloat16).requires_grad_()
    loss = mae_loss(low, target.detach().float())
    assert loss.dtype == torch.float32
    exact = (low.detach().double() - target.detach()).square().sum() / 7  # bf16 values exact
    torch.testing.assert_close(loss.double(), exact, atol=1e-5, rtol=1e-6)
    (grad,) = torch.autograd.grad(loss, low)
    assert grad.dtype == torch.bfloat16
    empty = torch.zeros(0, 4, 4, 2, requires_grad=True)
    loss = mae_loss(empty, torch.zeros(0, 4, 4, 2))
    loss.backward()
    assert loss.item() == 0.0 and empty.grad.shape == empty.shape


def test_mae_loss_ignores_invalid_patches():
    torch.manual_seed(0)
    mae = MotionMAE(SMALL)
    batch = _batch()
    loss_a, m = mae.loss(batch, torch.Generator().manual_seed(7))
    changed = {k: v.clone() for k, v in batch.items()}
    invalid = batch["atomic_mask"] < 0.5
    changed["atomic_flow"][invalid] = 50.0
    loss_b, _ = mae.loss(changed, torch.Generator().manual_seed(7))
    assert loss_a.item() == loss_b.item()
    changed["atomic_flow"][invalid] = float("nan")  # not even read into the loss or its gradient
    loss_c, _ = mae.loss(changed, torch.Generator().manual_seed(7))
    loss_c.backward()
    assert loss_c.item() == loss_a.item()
    assert all(torch.isfinite(p.grad).all() for p in mae.parameters() if p.grad is not None)
    n_valid = int((~invalid).sum())
    assert 0 < m["mae_masked"] < n_valid


def test_random_token_mask_counts():
    valid = torch.tensor([[True] * 6 + [False] * 2, [True] + [False] * 7, [False] * 8])
    g = torch.Generator().manual_seed(0)
    masked = random_token_mask(valid, 0.5, g)
    assert masked.sum(-1).tolist() == [3, 1, 0]  # floor(rho * n), at least one if any valid
    assert not (masked & ~valid).any()
    again = random_token_mask(valid, 0.5, torch.Generator().manual_seed(0))
    assert torch.equal(masked, again)


def _full_valid(seed=0, t=T):
    batch = _batch(seed, t=t)
    batch["atomic_mask"] = torch.ones_like(batch["atomic_mask"])
    return batch


def _changed(batch: dict, key: str, index: tuple, amount: float = 1.0) -> dict:
    other = {k: v.clone() for k, v in batch.items()}
    other[key][index] = other[key][index] + amount * torch.randn_like(other[key][index])
    return other


@pytest.mark.parametrize("use_coord_emb", [True, False])
def test_coordinate_embedding_switch(use_coord_emb):
    """Without the coordinate embedding the coordinates reach no output."""
    enc = _encoder(dataclasses.replace(SMALL, use_coord_emb=use_coord_emb))
    batch = _full_valid()
    a, b = _run(enc, batch), _run(enc, _changed(batch, "atomic_coords", (slice(None),)))
    assert torch.allclose(a.mat, b.mat) == (not use_coord_emb)
    assert torch.allclose(a.tokens, b.tokens) == (not use_coord_emb)
    assert (enc.coord_emb is None) == (not use_coord_emb)


@pytest.mark.parametrize("use_temp_emb", [True, False])
def test_temporal_embedding_switch(use_temp_emb):
    """Without the temporal embedding the frames' positions reach no output."""
    enc = _encoder(dataclasses.replace(SMALL, use_temp_emb=use_temp_emb))
    batch = _full_valid()
    seg = torch.zeros(B, T, dtype=torch.long)
    pos = torch.arange(T).expand(B, T)
    f, c, m = batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"]
    a = enc(f, c, m, positions=pos, segments=seg)
    b = enc(f, c, m, positions=pos + 7, segments=seg)
    assert torch.allclose(a.mat, b.mat, atol=1e-6) == (not use_temp_emb)
    assert (enc.temp_emb is None) == (not use_temp_emb)


@pytest.mark.parametrize("use_intra", [True, False])
def test_intra_frame_switch(use_intra):
    """Without intra-frame attention no token reads another token of its frame, no block holds
    an intra-attention module, and [MAT] still reads its frame (by the mean of its tokens)."""
    enc = _encoder(dataclasses.replace(SMALL, use_intra=use_intra))
    assert all((blk.intra is None) == (not use_intra) for blk in enc.blocks)
    batch = _full_valid()
    a = _run(enc, batch)
    b = _run(enc, _changed(batch, "atomic_flow", (slice(None), 2, 3)))  # token 3 of frame 2
    others = [k for k in range(K) if k != 3]
    mixed = not torch.allclose(a.tokens[:, 2, others], b.tokens[:, 2, others], atol=1e-6)
    assert mixed == use_intra
    assert not torch.allclose(a.mat[:, 2], b.mat[:, 2])  # [MAT] reads the frame either way
    torch.testing.assert_close(a.mat[:, :2], b.mat[:, :2])  # and never the future


@pytest.mark.parametrize("use_inter", [True, False])
def test_inter_frame_switch(use_inter):
    """Without inter-frame attention a frame's outputs read no other frame."""
    enc = _encoder(dataclasses.replace(SMALL, use_inter=use_inter))
    assert all((blk.inter is None) == (not use_inter) for blk in enc.blocks)
    batch = _full_valid()
    a, b = _run(enc, batch), _run(enc, _changed(batch, "atomic_flow", (slice(None), 1)))
    same_later = torch.allclose(a.mat[:, 2:], b.mat[:, 2:], atol=1e-6) and torch.allclose(
        a.tokens[:, 2:], b.tokens[:, 2:], atol=1e-6)
    assert same_later == (not use_inter)


def test_global_flow_switch_has_one_token_per_frame():
    cfg = dataclasses.replace(SMALL, global_flow=True)
    assert cfg.num_points == 1
    mae = MotionMAE(cfg)
    batch = _batch(k=1, t=6)
    batch["atomic_mask"][:, 1:] = 1.0
    loss, metrics = mae.loss(batch, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and metrics["mae_masked"] > 0  # frames masked over the clip
    assert mae.aggregate(batch).shape == (B, 6, cfg.dim)
    spec = TokenSpec.from_model(cfg)  # what data entering the model is checked against
    assert (spec.tokens_per_frame, spec.mode) == (1, "global")
    spec.check_arrays(batch, lead=2)
    with pytest.raises(ValueError, match="global mode: one token per frame"):
        spec.check_arrays(_batch(k=16), lead=2)


def test_bad_inputs_raise():
    enc = _encoder()
    batch = _batch()
    with pytest.raises(ValueError, match="atomic_flow"):
        TokenSpec.from_model(SMALL).check_arrays(
            {**batch, "atomic_flow": batch["atomic_flow"][..., :8, :, :]}, lead=2)
    with pytest.raises(ValueError, match="max_steps"):
        long = _batch(t=SMALL.max_steps + 1, b=1)
        _run(enc, long)
    with pytest.raises(ValueError, match="atomic_mask"):
        MotionMAE(SMALL).aggregate({"atomic_flow": batch["atomic_flow"]})
    with pytest.raises(ValueError, match="divisible"):
        DAEConfig(dim=30, heads=4)


@pytest.mark.parametrize("decoder_depth", [1, 2])
def test_loss_is_eq5_of_the_reconstruction_with_its_gradient(decoder_depth):
    """The loss runs the decoder's last output projection and MLP, and the output head, on
    the masked tokens alone: the same value and gradients as Eq. 5 over the full
    reconstruction."""
    torch.manual_seed(0)
    mae = MotionMAE(dataclasses.replace(SMALL, decoder_depth=decoder_depth))
    batch = _batch(seed=4)
    loss, metrics = mae.loss(batch, torch.Generator().manual_seed(5))
    grads = torch.autograd.grad(loss, list(mae.parameters()), allow_unused=True)
    masked = mae.sample_mask(batch["atomic_mask"], torch.Generator().manual_seed(5))
    pred = mae.reconstruct(batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"],
                           masked)
    ref = mae_loss(pred, batch["atomic_flow"], masked)
    ref_grads = torch.autograd.grad(ref, list(mae.parameters()), allow_unused=True)
    assert metrics["mae_masked"] == masked.sum().item() > 0
    torch.testing.assert_close(loss, ref)
    for g, r in zip(grads, ref_grads, strict=True):
        assert (g is None) == (r is None)
        if g is not None:
            torch.testing.assert_close(g, r)
