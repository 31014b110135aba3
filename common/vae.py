"""The convolutional VAE that compresses a grey observation o_t into its latent z_t (section II.B).

Encoder: stride-2 4x4 convolutions that halve the image until its shorter side is at most
``MIN_SIDE`` pixels, then one linear layer to (mu, log sigma^2) of size N_z each. Decoder: the
mirror image, a linear layer and transposed convolutions that retrace the encoder's exact feature
map sizes, so any (H, W) works -- 250x600 (``paper``) and 64x160 (``fast``) alike -- without
cropping or padding. All sizes come from the config passed in; nothing here is a module constant
except the rule that sets the depth.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dualm.common.config import VAEConfig

MIN_SIDE = 8
"""Downsampling stops once the shorter side of the feature map is at most this many pixels."""
MAX_CHANNELS = 256
"""Channel count cap; doubling per stage would otherwise reach 1024 at 250x600."""


def stage_sizes(image_shape: tuple[int, int]) -> list[tuple[int, int]]:
    """Feature-map (H, W) after each encoder stage; a 4x4/stride-2/pad-1 conv floors the halving."""
    h, w = image_shape
    if min(h, w) < 2 * MIN_SIDE:
        raise ValueError(f"VAE needs an image of at least {2 * MIN_SIDE} pixels a side, got {h}x{w}")
    sizes = []
    while min(h, w) > MIN_SIDE:
        h, w = h // 2, w // 2
        sizes.append((h, w))
    return sizes


class VAE(nn.Module):
    """Encoder f(.) and decoder of eq. (1); images are grey, H x W, one channel."""

    def __init__(self, image_shape: tuple[int, int], cfg: VAEConfig):
        super().__init__()
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.n_z = cfg.n_z
        self.kl_weight = cfg.kl_weight
        sizes = stage_sizes(self.image_shape)
        channels = [min(cfg.base_channels * 2**i, MAX_CHANNELS) for i in range(len(sizes))]
        # Output size of each decoder stage: the encoder's input size of the matching stage.
        self._up_sizes = [*reversed(sizes[:-1]), self.image_shape]
        self._bottom = (channels[-1], *sizes[-1])
        flat = channels[-1] * sizes[-1][0] * sizes[-1][1]
        ins = [1, *channels[:-1]]
        self.enc = nn.ModuleList(nn.Conv2d(i, o, 4, 2, 1) for i, o in zip(ins, channels, strict=True))
        self.enc_head = nn.Linear(flat, 2 * cfg.n_z)
        self.dec_head = nn.Linear(cfg.n_z, flat)
        outs = [*reversed(ins)]
        self.dec = nn.ModuleList(
            nn.ConvTranspose2d(i, o, 4, 2, 1) for i, o in zip(reversed(channels), outs, strict=True)
        )

    # ------------------------------------------------------------------------------- encoder
    def _features(self, images_uint8: Tensor) -> Tensor:
        """[B, H, W] uint8 -> [B, C*h*w] flattened bottom feature map."""
        x = images_uint8.unsqueeze(1).to(self.enc_head.weight.dtype) * (1.0 / 255.0)
        for conv in self.enc:
            x = F.relu(conv(x))
        return x.flatten(1)

    def encode(self, images_uint8: Tensor) -> tuple[Tensor, Tensor]:
        """[B, H, W] uint8 -> (mu [B, N_z], log sigma^2 [B, N_z])."""
        mu, logvar = self.enc_head(self._features(images_uint8)).chunk(2, dim=1)
        return mu, logvar

    def encode_mean(self, images_uint8: Tensor) -> Tensor:
        """[B, H, W] uint8 -> mu [B, N_z]: z_t as the policy and observation model see it.

        The rollout engine calls this batched under ``torch.inference_mode``; only the mu half of
        the head is computed.
        """
        w, b = self.enc_head.weight[: self.n_z], self.enc_head.bias[: self.n_z]
        return F.linear(self._features(images_uint8), w, b)

    # ------------------------------------------------------------------------------- decoder
    def decode(self, z: Tensor) -> Tensor:
        """[B, N_z] -> [B, H, W] float in [0, 1]."""
        x = F.relu(self.dec_head(z)).view(z.shape[0], *self._bottom)
        last = len(self.dec) - 1
        for i, (deconv, size) in enumerate(zip(self.dec, self._up_sizes, strict=True)):
            # output_size picks the output padding that undoes the encoder's floor division.
            x = deconv(x, output_size=list(size))
            x = torch.sigmoid(x) if i == last else F.relu(x)
        return x.squeeze(1)

    # ------------------------------------------------------------------------------ training
    def forward(self, images_uint8: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """[B, H, W] uint8 -> (reconstruction [B, H, W], mu [B, N_z], log sigma^2 [B, N_z]).

        The decoder sees a reparameterised sample z = mu + sigma * eps, so gradients reach the
        encoder through the sampling step.
        """
        mu, logvar = self.encode(images_uint8)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decode(z), mu, logvar

    def loss(self, images_uint8: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. (1) averaged over the batch: (total, reconstruction, KL), each a scalar.

        The reconstruction term is the squared L2 distance summed over the image (the Gaussian
        log-likelihood up to constants); summing, not averaging, over pixels keeps the KL term
        from swamping it and collapsing the latent space.
        """
        recon, mu, logvar = self(images_uint8)
        target = images_uint8.to(recon.dtype) * (1.0 / 255.0)
        rec = (recon - target).pow(2).flatten(1).sum(1).mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
        return rec + self.kl_weight * kl, rec, kl
