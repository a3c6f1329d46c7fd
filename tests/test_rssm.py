"""RSSM, conv encoder/decoder and image likelihood: shapes, resets, KL, error messages."""

import math

import pytest
import torch

from drp_models.config import RSSMConfig, get_preset
from drp_models.networks import MLP, ConvDecoder, ConvEncoder, image_nll, postprocess, preprocess
from drp_models.rssm import RSSM, RSSMState, categorical_kl

CFG = RSSMConfig(deter=32, hidden=32, stoch=4, classes=5)


def _rssm(action_dim: int = 3, embed_dim: int = 7) -> RSSM:
    torch.manual_seed(0)
    return RSSM(CFG, embed_dim, action_dim)


def test_observe_and_img_step_shapes():
    rssm = _rssm()
    b, t = 2, 6
    post, prior = rssm.observe(torch.randn(b, t, 7), torch.randn(b, t, 3),
                               torch.zeros(b, t, dtype=torch.bool))
    for s in (post, prior):
        assert s.deter.shape == (b, t, 32)
        assert s.stoch.shape == (b, t, 20)
        assert s.logits.shape == (b, t, 4, 5)
    # the stochastic sample is one-hot per variable
    onehot = post.stoch.reshape(b, t, 4, 5)
    assert torch.allclose(onehot.sum(-1), torch.ones(b, t, 4))
    assert torch.allclose(onehot, onehot.round(), atol=1e-6)
    nxt = rssm.img_step(post.index((slice(None), -1)), torch.randn(b, 3))
    assert nxt.deter.shape == (b, 32) and nxt.logits.shape == (b, 4, 5)
    assert rssm.feature(post).shape == (b, t, rssm.feature_dim)
    assert rssm.feature_dim == 32 + 20
    roll = rssm.imagine(nxt, torch.randn(b, 4, 3))
    assert roll.deter.shape == (b, 4, 32)


def test_is_first_resets_state_and_action():
    rssm = _rssm()
    b = 3
    embed = torch.randn(b, 7)
    busy = RSSMState(torch.randn(b, 32), torch.rand(b, 20), torch.randn(b, 4, 5))
    first = torch.ones(b, dtype=torch.bool)
    torch.manual_seed(1)
    post_a, prior_a = rssm.obs_step(busy, torch.randn(b, 3), embed, first)
    torch.manual_seed(1)
    post_b, prior_b = rssm.obs_step(rssm.initial(b), torch.zeros(b, 3), embed, first)
    assert torch.equal(prior_a.deter, prior_b.deter)
    assert torch.equal(post_a.logits, post_b.logits)
    # without the reset the carried state matters
    torch.manual_seed(1)
    post_c, _ = rssm.obs_step(busy, torch.randn(b, 3), embed, torch.zeros(b, dtype=torch.bool))
    assert not torch.allclose(post_c.deter, post_a.deter)


def test_action_free_rssm():
    rssm = _rssm(action_dim=0)
    post, prior = rssm.observe(torch.randn(2, 4, 7), None, torch.zeros(2, 4, dtype=torch.bool))
    assert post.deter.shape == (2, 4, 32)
    assert rssm.imagine(post.index((slice(None), -1)), None, horizon=3).deter.shape == (2, 3, 32)


def test_kl_balance_0_8_splits_the_gradient_between_prior_and_posterior():
    """loss = 0.8 KL[sg(q) || p] + 0.2 KL[q || sg(p)]: the prior's logits get 0.8 of the plain
    KL's gradient and the posterior's 0.2, while the value is the KL itself (no free nats);
    with free nats above the KL the loss is the constant and no gradient flows."""
    rssm = _rssm()
    post, prior = rssm.observe(torch.randn(4, 5, 7), torch.randn(4, 5, 3),
                               torch.zeros(4, 5, dtype=torch.bool))

    def grads(fn):
        q = post.logits.detach().requires_grad_(True)
        p = prior.logits.detach().requires_grad_(True)
        fn(RSSMState(post.deter, post.stoch, q), RSSMState(prior.deter, prior.stoch, p)).backward()
        return q.grad, p.grad

    plain_q, plain_p = grads(lambda q, p: categorical_kl(q.logits, p.logits).mean())
    bal_q, bal_p = grads(lambda q, p: rssm.kl_loss(q, p, balance=0.8, free_nats=0.0)[0])
    torch.testing.assert_close(bal_p, 0.8 * plain_p)
    torch.testing.assert_close(bal_q, 0.2 * plain_q)
    loss, kl = rssm.kl_loss(post, prior, balance=0.8, free_nats=0.0)
    torch.testing.assert_close(loss, kl)
    free_q, free_p = grads(lambda q, p: rssm.kl_loss(q, p, balance=0.8, free_nats=1e3)[0])
    assert free_q.abs().sum() == 0 and free_p.abs().sum() == 0


def test_kl_balance_splits_gradients():
    rssm = _rssm()
    post, prior = rssm.observe(torch.randn(2, 3, 7), torch.randn(2, 3, 3),
                               torch.zeros(2, 3, dtype=torch.bool))
    post_logits = post.logits.detach().requires_grad_(True)
    prior_logits = prior.logits.detach().requires_grad_(True)
    p = RSSMState(post.deter, post.stoch, post_logits)
    q = RSSMState(prior.deter, prior.stoch, prior_logits)
    loss, _ = rssm.kl_loss(p, q, balance=1.0, free_nats=0.0)
    loss.backward()
    assert post_logits.grad.abs().sum() == 0  # alpha = 1: only the prior is trained
    assert prior_logits.grad.abs().sum() > 0


def test_rssm_bad_inputs():
    rssm = _rssm()
    first = torch.zeros(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="action"):
        rssm.observe(torch.randn(2, 3, 7), torch.randn(2, 3, 5), first)
    with pytest.raises(ValueError, match="action_dim=3"):
        rssm.img_step(rssm.initial(2), None)
    with pytest.raises(ValueError, match="embed"):
        rssm.observe(torch.randn(2, 3, 8), torch.randn(2, 3, 3), first)


def test_conv_encoder_decoder_shapes_and_nll():
    cfg = get_preset("small").image
    torch.manual_seed(0)
    enc = ConvEncoder(cfg)
    dec = ConvDecoder(10, cfg)
    px = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    e = enc(px)
    assert e.shape == (2, 3, enc.embed_dim) and enc.embed_dim == 32 * cfg.cnn_depth
    img = dec(torch.randn(2, 3, 10))
    assert img.shape == (2, 3, 64, 64, 3)
    x = preprocess(px)
    assert x.min() >= -0.5 and x.max() <= 0.5
    assert torch.equal(postprocess(x), px)
    # unit-variance Gaussian: at the target, -ln p is the normaliser per pixel
    assert image_nll(x, px).item() == pytest.approx(64 * 64 * 3 * 0.5 * math.log(2 * math.pi))
    # elsewhere: per frame, the sum over pixels of 0.5 (mean - x)^2 + ln sqrt(2 pi); mean over
    # frames. The target is read in the [-0.5, 0.5] scale from uint8 or float alike.
    assert torch.equal(x, px.float() / 255.0 - 0.5)
    mean = img.detach().requires_grad_()
    by_pixel = (0.5 * (mean - x) ** 2 + 0.5 * math.log(2 * math.pi)).sum((-3, -2, -1)).mean()
    nll = image_nll(mean, px)
    torch.testing.assert_close(nll, by_pixel)
    torch.testing.assert_close(image_nll(mean, x), by_pixel)
    grad, = torch.autograd.grad(nll, mean)
    torch.testing.assert_close(grad, (mean - x).detach() / 6)
    with pytest.raises(ValueError, match="64, 64, 3"):
        enc(torch.zeros(2, 32, 32, 3))
    with pytest.raises(ValueError, match="uint8"):
        preprocess(torch.zeros(2, 2))
    assert MLP(4, 2, hidden=8, layers=2)(torch.randn(5, 4)).shape == (5, 2)
