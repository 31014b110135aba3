"""The VAE of eq. (1): shapes for both presets and odd sizes, mu path, and that it learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dualm.common import vae as vae_module
from dualm.common.config import VAEConfig, load_preset
from dualm.common.vae import VAE


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.mark.parametrize("name", ["fast", "paper"])
def test_shapes_of_both_presets(name):
    preset = load_preset(name)
    h, w = preset.env.image_shape
    vae = VAE(preset.env.image_shape, preset.vae)
    x = torch.randint(0, 256, (2, h, w), dtype=torch.uint8)
    recon, mu, logvar = vae(x)
    assert recon.shape == (2, h, w) and mu.shape == logvar.shape == (2, preset.vae.n_z)
    assert vae.encode_mean(x).shape == (2, preset.vae.n_z)
    out = vae.decode(torch.randn(3, preset.vae.n_z))
    assert out.shape == (3, h, w) and out.min() >= 0 and out.max() <= 1


@pytest.mark.parametrize("shape", [(37, 91), (250, 601), (64, 161)])
def test_decoder_retraces_odd_sizes_exactly(shape):
    for encoder in (VAEConfig().encoder, ((8, 8, 4), (16, 4, 2), (32, 4, 2))):
        vae = VAE(shape, VAEConfig(encoder=encoder))
        assert vae.decode(torch.zeros(1, vae.n_z)).shape == (1, *shape)


def test_too_small_an_image_is_a_clear_error():
    with pytest.raises(ValueError, match="shrink"):
        VAE((6, 6), VAEConfig(encoder=((8, 4, 4), (8, 4, 4))))


def test_encode_mean_is_mu_and_takes_raw_uint8():
    torch.manual_seed(0)
    vae = VAE((64, 160), VAEConfig()).eval()
    x = torch.randint(0, 256, (4, 64, 160), dtype=torch.uint8)
    with torch.inference_mode():
        mu, _ = vae.encode(x)
        assert torch.allclose(vae.encode_mean(x), mu, atol=1e-6)
        recon, mu2, _ = vae(x, sample=False)
        assert torch.allclose(recon, vae.decode(mu), atol=1e-6)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="no oneDNN in this torch")
@pytest.mark.parametrize("name", ["fast", "paper"])
def test_the_rollout_encoder_gives_one_image_the_bits_of_a_block(name):
    """The engine's encoder calls oneDNN at every batch size; ``F.conv2d`` would send one image of
    a small 3x3 layer down another path (other bits on some CPUs); at 8 images, where ``F.conv2d``
    picks oneDNN itself, the two are the same kernel."""
    preset = load_preset(name)
    torch.manual_seed(0)
    vae = VAE(preset.env.image_shape, preset.vae).eval().channels_last()
    x = torch.randint(0, 256, (8, *preset.env.image_shape), dtype=torch.uint8)
    with torch.inference_mode():
        block = vae.conv_features(x)
        for i in range(3):
            assert torch.equal(vae.conv_features(x[i : i + 1]), block[i : i + 1])
        y = x.unsqueeze(1).float().mul_(1 / 255).contiguous(memory_format=torch.channels_last)
        for conv in vae.enc:
            assert torch.equal(vae_module._onednn_conv(conv, y), conv(y))
            y = torch.relu(conv(y))


def synthetic_frames(n: int, shape=(64, 160), seed: int = 0) -> torch.Tensor:
    """Sky over ground at a random height with a white box: the walker's images, simplified."""
    rng = np.random.default_rng(seed)
    h, w = shape
    frames = np.full((n, h, w), 220, np.uint8)
    for f in frames:
        f[rng.integers(h // 3, h - 4):] = 110
        x, y = rng.integers(0, w - 12), rng.integers(0, h - 8)
        f[y : y + 6, x : x + 10] = 255
    return torch.from_numpy(frames)


def test_loss_goes_down_by_a_clear_margin():
    torch.manual_seed(0)
    vae = VAE((64, 160), VAEConfig())
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    x = synthetic_frames(32)
    losses = []
    for _ in range(40):
        loss, rec, kl = vae.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        assert kl.item() >= 0
    assert np.mean(losses[-5:]) < 0.3 * losses[0]
