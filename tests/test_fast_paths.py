"""The faster formulations compute the same function as the plain ones they replace, and the
decoded-frames estimate is the mean over the frames it picks."""

import math

import pytest
import torch

from drp_models import dae
from drp_models.attention import (
    CPU_SHORT_ROW_KEYS,
    CPU_WRITTEN_OUT_MAX_KEYS,
    attend,
    attend_stacked,
)
from drp_models.config import DAEConfig, ImageConfig, RSSMConfig
from drp_models.context import ContextDecoder, ContextEncoder, CrossAttention
from drp_models.latent_dynamics import sample_frames, select_frames
from drp_models.mae import MotionMAE
from drp_models.networks import (
    ConvDecoder,
    ConvEncoder,
    conv_transpose_by_phases,
    image_nll,
    preprocess,
)
from drp_models.optim import adam
from drp_models.rssm import RSSM


def test_conv_decoder_first_layer_as_a_matrix_product():
    torch.manual_seed(0)
    dec = ConvDecoder(40, ImageConfig(cnn_depth=4))
    feat = torch.randn(3, 5, 40)
    plain = dec.net(dec.linear(feat.reshape(15, 40)).reshape(15, 128, 1, 1))
    reference = dec.reference(feat)
    torch.testing.assert_close(reference, plain.permute(0, 2, 3, 1).reshape(3, 5, 64, 64, 3))
    torch.testing.assert_close(dec(feat), reference, atol=1e-5, rtol=0)


def test_conv_decoder_under_cpu_bf16_autocast_follows_its_float32_function():
    """Under CPU bf16 autocast the decoder mixes precisions (its second layer in float32):
    output and gradients within bf16 rounding of the float32 decoder's."""
    torch.manual_seed(0)
    dec = ConvDecoder(40, ImageConfig(cnn_depth=4))
    feat = torch.randn(2, 3, 40)
    grad = torch.randn(2, 3, 64, 64, 3)

    seen = []
    dec.net[2].register_forward_hook(lambda mod, args, out: seen.append(out.dtype))

    def run(bf16):
        dec.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = dec(feat) if bf16 else dec.reference(feat)  # against the plain stack
        out.float().backward(grad)
        return out.float(), dec.net[2].weight.grad.clone(), dec.linear.weight.grad.clone()

    mixed = run(True)
    assert seen == [torch.float32]  # the second layer left autocast
    for got, want in zip(mixed, run(False), strict=True):
        scale = want.abs().max()
        torch.testing.assert_close(got / scale, want / scale, atol=1.5e-2, rtol=0)


@pytest.mark.parametrize("kernel, padding, size", [(6, 0, 5), (4, 1, 4), (4, 0, 3), (2, 0, 3)])
def test_transposed_conv_by_phases_is_the_library_map_with_its_gradients(kernel, padding, size):
    torch.manual_seed(0)
    conv = torch.nn.ConvTranspose2d(3, 5, kernel, stride=2, padding=padding).double()
    x = torch.randn(2, 3, size, size, dtype=torch.float64, requires_grad=True)
    got, want = conv_transpose_by_phases(x, conv), conv(x)
    assert got.shape == want.shape and got.stride(1) == 1  # channels-last layout
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    grad = torch.randn_like(want)
    inputs = [x, conv.weight, conv.bias]
    for g, ref in zip(torch.autograd.grad(got, inputs, grad),
                      torch.autograd.grad(want, inputs, grad), strict=True):
        torch.testing.assert_close(g, ref, atol=1e-12, rtol=0)
    for bad in (torch.nn.ConvTranspose2d(3, 5, 5, stride=2),
                torch.nn.ConvTranspose2d(3, 5, 4, stride=1),
                torch.nn.ConvTranspose2d(3, 5, 4, stride=2, output_padding=1)):
        with pytest.raises(ValueError, match="stride 2"):
            conv_transpose_by_phases(x.float(), bad)


@pytest.mark.parametrize("uint8", [True, False])
def test_conv_encoder_matches_the_plain_conv_stack_with_its_gradients(uint8):
    """The encoder folds the preprocessing into its first conv (uint8 frames) and computes its
    last conv as a product over patches: the same map, and the same gradients, as the library's
    convolutions on the preprocessed frames."""
    torch.manual_seed(0)
    enc = ConvEncoder(ImageConfig(cnn_depth=4))
    pixels = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    plain_in = preprocess(pixels).reshape(6, 64, 64, 3).permute(0, 3, 1, 2)
    plain = enc.net(plain_in).reshape(2, 3, enc.embed_dim)  # flattened as (C, H, W)
    out = enc(pixels if uint8 else preprocess(pixels))
    torch.testing.assert_close(out, plain, atol=1e-5, rtol=1e-5)
    weights = [p for p in enc.parameters()]
    grads = torch.autograd.grad(out.square().sum(), weights)
    plain_grads = torch.autograd.grad(plain.square().sum(), weights)
    for g, ref in zip(grads, plain_grads, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-4, rtol=1e-4)


def _plain_cross_attention(layer: CrossAttention, x, context, frames):
    """The per-frame reference: the context copied to every frame, then nn.MultiheadAttention."""
    n, c, h, w = x.shape
    ctx = context.repeat_interleave(frames, dim=0)
    q = layer.norm_q(x.flatten(2).transpose(1, 2))
    kv = layer.norm_kv(ctx.flatten(2).transpose(1, 2))
    out = layer.attn(q, kv, kv, need_weights=False)[0]
    return x + out.transpose(1, 2).reshape(n, c, h, w)


def test_cross_attention_keys_once_per_sequence_match_per_frame_copies():
    torch.manual_seed(0)
    layer = CrossAttention(8, heads=2, drop=0.75).eval()
    x, context = torch.randn(6, 8, 4, 4), torch.randn(2, 8, 4, 4)
    torch.testing.assert_close(layer(x, context, frames=3),
                               _plain_cross_attention(layer, x, context, 3), atol=1e-5, rtol=0)
    layer.train()  # dropping: each frame keeps 25% of its own sequence's context tokens
    changed = context.clone()
    changed[1] += torch.randn_like(changed[1])
    torch.manual_seed(5)
    a = layer(x, context, frames=3)
    torch.manual_seed(5)
    b = layer(x, changed, frames=3)
    torch.testing.assert_close(a[:3], b[:3])  # sequence 0 never reads sequence 1's context
    assert not torch.allclose(a[3:], b[3:])
    with pytest.raises(ValueError, match="contexts"):
        layer(x, context, frames=2)


def test_context_decoder_matches_per_frame_reference():
    torch.manual_seed(0)
    cfg = ImageConfig(cnn_depth=4)
    enc, dec = ContextEncoder(cfg), ContextDecoder(20, cfg, heads=2).eval()
    frames = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    feat = torch.randn(2, 3, 20)
    maps = enc(frames)
    x = dec.linear(feat.reshape(6, 20)).reshape(6, 32, 4, 4)
    ctx = [maps[2], maps[1]]
    for i, up in enumerate(dec.ups):
        x = up(x)
        if i < 2:
            x = _plain_cross_attention(dec.cross[i], x, ctx[i], 3)
    ref = dec.out(x).permute(0, 2, 3, 1).reshape(2, 3, 64, 64, 3)
    torch.testing.assert_close(dec(feat, maps), ref, atol=1e-5, rtol=0)


def test_context_decoder_under_cpu_bf16_autocast_follows_its_float32_function(monkeypatch):
    """Under CPU bf16 autocast the context decoder's last two upsamplings take the phase form
    (in float32 the library's kernels): output and gradients within bf16 rounding."""
    import drp_models.context as context

    calls = []
    monkeypatch.setattr(context, "conv_transpose_by_phases",
                        lambda x, conv: calls.append(x.dtype) or conv_transpose_by_phases(x, conv))
    torch.manual_seed(0)
    cfg = ImageConfig(cnn_depth=4)
    enc, dec = ContextEncoder(cfg), ContextDecoder(20, cfg, heads=2).eval()
    maps = enc(torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8))
    feat, grad = torch.randn(2, 3, 20), torch.randn(2, 3, 64, 64, 3)

    def run(bf16):
        dec.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = dec(feat, [m.detach() for m in maps])
        out.float().backward(grad)
        return out.float(), dec.out.weight.grad.clone(), dec.linear.weight.grad.clone()

    want = run(False)
    assert calls == []
    got = run(True)
    assert calls == [torch.bfloat16, torch.bfloat16]
    for g, w in zip(got, want, strict=True):
        scale = w.abs().max()
        torch.testing.assert_close(g / scale, w / scale, atol=2e-2, rtol=0)


def test_sample_frames_and_the_decoded_mean():
    gen = torch.Generator().manual_seed(0)
    assert sample_frames(4, 10, 1.0, gen, "cpu") is None
    idx = sample_frames(4, 10, 0.25, gen, "cpu")
    assert idx.shape == (4, math.ceil(2.5))
    assert all(len(set(row.tolist())) == 3 and row.tolist() == sorted(row.tolist())
               for row in idx)
    with pytest.raises(ValueError):
        sample_frames(4, 10, 0.0, gen, "cpu")
    pixels = torch.randint(0, 256, (4, 10, 64, 64, 3), dtype=torch.uint8)
    mean = torch.zeros(4, 10, 64, 64, 3)
    picked = image_nll(select_frames(mean, idx), select_frames(pixels, idx))
    by_hand = torch.stack([image_nll(mean[b, idx[b]], pixels[b, idx[b]]) for b in range(4)])
    torch.testing.assert_close(picked, by_hand.mean())
    # over many draws the estimate is unbiased for the mean over all frames
    full = image_nll(mean, pixels)
    draws = torch.stack([image_nll(select_frames(mean, i), select_frames(pixels, i))
                         for i in (sample_frames(4, 10, 0.25, gen, "cpu") for _ in range(400))])
    assert abs(float(draws.mean() - full)) < 0.01 * float(full)


def test_latent_sampling_draws_each_class_with_its_probability():
    torch.manual_seed(0)
    rssm = RSSM(RSSMConfig(deter=8, hidden=8, stoch=1, classes=4), 4, 0)
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4])
    logits = probs.log().expand(20000, 1, 4)
    counts = rssm._sample(logits).reshape(20000, 4).sum(0) / 20000
    torch.testing.assert_close(counts, probs, atol=0.015, rtol=0)
    one = rssm._sample(torch.tensor([[[0.0, -1e9, -1e9, -1e9]]]))
    assert one.tolist() == [[1.0, 0.0, 0.0, 0.0]]


def test_fused_adam_takes_the_plain_adam_step():
    torch.manual_seed(0)
    a, b = torch.nn.Linear(6, 3), torch.nn.Linear(6, 3)
    b.load_state_dict(a.state_dict())
    opt_a, opt_b = adam(a.parameters(), 1e-2, fused=True), adam(b.parameters(), 1e-2, fused=False)
    for _ in range(5):
        x = torch.randn(8, 6)
        for m, opt in ((a, opt_a), (b, opt_b)):
            opt.zero_grad()
            m(x).square().mean().backward()
            opt.step()
    torch.testing.assert_close(a.weight, b.weight, atol=1e-6, rtol=0)


def test_attention_under_cpu_bf16_autocast_matches_float32_and_returns_bf16():
    torch.manual_seed(0)
    q, k, v = (torch.randn(3, 2, 5, 4, requires_grad=True) for _ in range(3))
    mask = torch.rand(3, 1, 5, 5) > 0.3
    mask |= torch.eye(5, dtype=torch.bool)
    reference = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    (grad_q,) = torch.autograd.grad(reference.sum(), q)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inputs = [x.to(torch.bfloat16) for x in (q, k, v)]
        out = attend(*inputs, mask)
    assert out.dtype == torch.bfloat16
    (grad_bf16,) = torch.autograd.grad(out.float().sum(), q)
    # bf16 inputs (8 mantissa bits), float32 attention: within bf16 rounding of the reference
    torch.testing.assert_close(out.float(), reference, atol=3e-2, rtol=3e-2)
    torch.testing.assert_close(grad_bf16, grad_q, atol=5e-2, rtol=5e-2)
    torch.testing.assert_close(attend(q, k, v, mask), reference)


@pytest.mark.parametrize("keys", [1, 9, CPU_SHORT_ROW_KEYS, 17, CPU_WRITTEN_OUT_MAX_KEYS, 40])
@pytest.mark.parametrize("masked", [True, False])
@pytest.mark.parametrize("queries", [1, 6])
def test_attention_on_cpu_is_scaled_dot_product_attention_with_its_gradients(keys, masked,
                                                                              queries):
    """Short key axes take written-out products and a softmax on CPU (one query: broadcast
    products), long ones the library kernel: the same outputs and gradients as
    scaled_dot_product_attention either way."""
    torch.manual_seed(0)
    q = torch.randn(3, 2, queries, 8, dtype=torch.float64, requires_grad=True)
    k, v = (torch.randn(3, 2, keys, 8, dtype=torch.float64, requires_grad=True)
            for _ in range(2))
    mask = None
    if masked:
        mask = torch.rand(3, 1, queries, keys) > 0.4
        mask[..., 0] = True  # every row reads a key
    weights = torch.randn(3, 2, queries, 8, dtype=torch.float64)

    def run(fn):
        out = fn(q, k, v, mask)
        return (out, *torch.autograd.grad((out * weights).sum(), (q, k, v)))

    sdpa = torch.nn.functional.scaled_dot_product_attention
    reference = run(lambda *a: sdpa(a[0], a[1], a[2], attn_mask=a[3]))
    for got, want in zip(run(attend), reference, strict=True):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("length", [1, 9, CPU_SHORT_ROW_KEYS, 17, CPU_WRITTEN_OUT_MAX_KEYS, 40])
@pytest.mark.parametrize("mask_shape", [None, (3, 1, 1), (3, 1, -1), (1, 1, -1)])
def test_stacked_self_attention_is_attention_of_its_slices_with_its_gradients(length,
                                                                             mask_shape):
    """attend_stacked (on CPU up to 32 keys one autograd function over the stacked q | k | v,
    beyond them the library kernel) gives the outputs and the gradient of ``attend`` over the
    three slices, the heads merged, for key masks, full masks and a mask shared by the
    batch."""
    torch.manual_seed(0)
    heads, dh = 2, 4
    qkv = torch.randn(3, length, 3 * heads * dh, dtype=torch.float64, requires_grad=True)
    mask = None
    if mask_shape is not None:
        mask = torch.rand(*(length if s == -1 else s for s in mask_shape), length) > 0.4
        mask |= torch.eye(length, dtype=torch.bool)[: mask.shape[-2]]  # every row reads a key
    weights = torch.randn(3, length, heads * dh, dtype=torch.float64)

    def reference(x):
        q, k, v = x.view(3, length, 3, heads, dh).permute(2, 0, 3, 1, 4)
        return attend(q, k, v, mask).transpose(1, 2).reshape(3, length, heads * dh)

    got, want = attend_stacked(qkv, heads, mask), reference(qkv)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    (grad,) = torch.autograd.grad((got * weights).sum(), qkv)
    (grad_want,) = torch.autograd.grad((want * weights).sum(), qkv)
    torch.testing.assert_close(grad, grad_want, atol=1e-12, rtol=1e-10)
    with pytest.raises(ValueError, match="3 x heads"):
        attend_stacked(qkv[..., 1:], heads, mask)


def test_stacked_self_attention_under_cpu_bf16_autocast_computes_in_float32():
    """bf16 inputs under CPU autocast: a bf16 result within bf16 rounding of the float32
    attention of the same (rounded) inputs, and a bf16 gradient."""
    torch.manual_seed(0)
    qkv = torch.randn(4, 9, 24).to(torch.bfloat16).requires_grad_()
    mask = torch.rand(4, 1, 1, 9) > 0.3
    mask[..., 0] = True
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attend_stacked(qkv, 2, mask)
    assert out.dtype == torch.bfloat16
    (grad,) = torch.autograd.grad(out.float().sum(), qkv)
    assert grad.dtype == torch.bfloat16
    exact = qkv.detach().float().requires_grad_()
    want = attend_stacked(exact, 2, mask)
    (grad_want,) = torch.autograd.grad(want.sum(), exact)
    torch.testing.assert_close(out.float(), want, atol=1e-2, rtol=1e-2)
    torch.testing.assert_close(grad.float(), grad_want, atol=2e-2, rtol=2e-2)


def test_dae_attention_projects_queries_keys_and_values_of_one_input_by_one_product():
    torch.manual_seed(0)
    layer = dae.Attention(8, heads=2)
    x, other = torch.randn(3, 5, 8), torch.randn(3, 4, 8)
    qkv = layer.project(x)
    torch.testing.assert_close(qkv[..., :8], layer.q(x), atol=1e-6, rtol=0)
    torch.testing.assert_close(qkv[..., 8:], layer.kv(x), atol=1e-6, rtol=0)
    allowed = torch.ones(3, 1, 5, 5, dtype=torch.bool)
    want = layer.out(layer.mix(layer.q(x), layer.kv(x), allowed))
    torch.testing.assert_close(layer(x, x, allowed), want, atol=1e-6, rtol=0)
    to_other = torch.ones(3, 1, 5, 4, dtype=torch.bool)
    cross = layer(x, other, to_other)  # two inputs: two products
    torch.testing.assert_close(cross, layer.out(layer.mix(layer.q(x), layer.kv(other), to_other)))
    grads = torch.autograd.grad(layer(x, x, allowed).square().sum(), list(layer.parameters()))
    ref = torch.autograd.grad(want.square().sum(), list(layer.parameters()))
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("segmented", [False, True])
@pytest.mark.parametrize("ablation", [{}, {"use_intra": False}, {"use_inter": False}])
def test_dae_packing_the_tokens_that_take_part_keeps_outputs_and_gradients(ablation, segmented,
                                                                            monkeypatch):
    """The MAE pass packs the valid visible tokens of each frame (and the inter-frame
    attention follows each keypoint over the frames where it takes part): the same [MAT], the
    same per-keypoint outputs (zero for the others) and the same gradients as computing every
    token, for one causal clip and for clips cut into segments; NaN in invalid slots stays
    out."""
    torch.manual_seed(0)
    cfg = DAEConfig(dim=32, depth=2, heads=4, decoder_dim=16, decoder_depth=1, decoder_heads=2,
                    num_points=6, patch_size=4, **ablation)
    mae = MotionMAE(cfg).double()  # float64: no rounding noise between the two orders
    flow = torch.randn(3, 7, 6, 4, 4, 2, dtype=torch.float64)
    coords = torch.rand(3, 7, 6, 2, dtype=torch.float64)
    valid = torch.rand(3, 7, 6) > 0.2
    flow[~valid] = float("nan")
    visible = ~mae.sample_mask(valid, torch.Generator().manual_seed(1))
    causal = torch.ones(7, 7, dtype=torch.bool).tril()[None]
    assert dae.TokenPacking.of(valid & visible, causal) is not None  # this case packs

    time = {}
    if segmented:  # two segments per clip, cut at different frames
        segments = torch.tensor([[0, 0, 0, 1, 1, 1, 1], [0, 1, 1, 1, 1, 1, 1],
                                 [0, 0, 0, 0, 0, 1, 1]])
        positions = torch.tensor([[0, 1, 2, 0, 1, 2, 3], [0, 0, 1, 2, 3, 4, 5],
                                  [0, 1, 2, 3, 4, 0, 1]])
        time = {"segments": segments, "positions": positions}

    def run():
        out = mae.encoder(flow, coords, valid, visible=visible, **time)
        loss = out.mat.square().sum() + out.tokens.square().sum()
        return out, torch.autograd.grad(loss, list(mae.encoder.parameters()))

    packed, packed_grads = run()
    monkeypatch.setattr(dae.TokenPacking, "of", staticmethod(lambda ok, time_ok: None))
    plain, plain_grads = run()
    assert torch.isfinite(packed.tokens).all()
    assert (packed.tokens[~(valid & visible)] == 0).all()
    torch.testing.assert_close(packed.mat, plain.mat, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(packed.tokens, plain.tokens, atol=1e-10, rtol=1e-10)
    for got, want in zip(packed_grads, plain_grads, strict=True):
        torch.testing.assert_close(got, want, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("action_dim", [3, 0])
def test_observe_is_obs_step_over_the_sequence(action_dim):
    """observe's rearranged loop against obs_step, fed observe's own samples: every
    deterministic output agrees, through episode starts inside the sequence."""
    torch.manual_seed(0)
    rssm = RSSM(RSSMConfig(deter=16, hidden=12, stoch=3, classes=4), 7, action_dim)
    b, t = 3, 6
    embed = torch.randn(b, t, 7)
    action = torch.randn(b, t, action_dim) if action_dim else None
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 3] = True
    post, prior = rssm.observe(embed, action, is_first)
    state = rssm.initial(b)
    for i in range(t):
        act = None if action is None else action[:, i]
        ref_post, ref_prior = rssm.obs_step(state, act, embed[:, i], is_first[:, i])
        torch.testing.assert_close(post.deter[:, i], ref_post.deter)
        torch.testing.assert_close(prior.deter[:, i], ref_prior.deter)
        torch.testing.assert_close(post.logits[:, i], ref_post.logits)
        torch.testing.assert_close(prior.logits[:, i], ref_prior.logits)
        state = post.index((slice(None), i))  # continue from observe's own sample
    onehot = prior.stoch.reshape(b, t, 3, 4)
    torch.testing.assert_close(onehot.sum(-1), torch.ones(b, t, 3))
