"""The convolutional VAE that compresses a grey observation o_t into its latent z_t (section II.B).

Encoder: the convolution stages of ``VAEConfig.encoder`` (channels, kernel, stride each, ReLU
after each), then one linear layer to (mu, log sigma^2) of size N_z each. Decoder: the mirror
image, a linear layer and transposed convolutions that retrace the encoder's exact feature-map
sizes, so any (H, W) works -- 250x600 (``paper``) and 64x160 (``fast``) alike -- without cropping
or padding. All sizes come from the config passed in.

The encoder runs once per environment step in every rollout, so the presets keep it light (a
strided first stage; see docs/ARCHITECTURE.md): it, not the LSTMs, sets the closed loop's speed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dualm.common.config import ENCODER_RUNTIMES, VAEConfig
from dualm.common.errors import InvalidInput

_ONEDNN = torch.backends.mkldnn.is_available()


def _onednn_conv(conv: nn.Module, x: Tensor) -> Tensor:
    """``conv(x)`` through oneDNN at every batch size. ``F.conv2d`` sends a single image of a
    3x3 layer with at most 20,480 input values to ATen's own im2col + BLAS path instead, and on
    some CPUs (AVX2 AMD EPYC: measured) that sums in another order than oneDNN at two images or
    more, so one live row would not get the bits it gets in a full block. Where ``F.conv2d``
    picks oneDNN itself (fp32 on the CPU, strided or wider than 1x1, more than one image: every
    call of the presets' encoders at two images or more), this is the same kernel and the same
    bits."""
    c = cast(nn.Conv2d, conv)  # the encoder's stages (their padding is always a tuple of ints)
    return torch.mkldnn_convolution(x, c.weight, c.bias, cast(tuple[int, int], c.padding),
                                    c.stride, c.dilation, c.groups)


def _padding(kernel: int, stride: int) -> int:
    # Floors the division by the stride for even kernels (4/2 -> 1, 8/4 -> 2, 4/4 -> 0).
    return max((kernel - stride + 1) // 2, 0)


Convs = Callable[[Tensor], Tensor]
"""images [B, H, W] uint8 -> features [B, C*h*w]: the encoder's convolutions on one runtime."""


def live_rows(convs: Convs, images_uint8: Tensor, live: list[int] | None = None) -> Tensor:
    """``convs`` of every image, or of the ``live`` rows only (sorted, distinct; the other rows
    of the result are zeros): a block with idle rows convolves its busy ones alone."""
    if live is None:
        return convs(images_uint8)
    lo, hi = live[0], live[-1] + 1
    # consecutive rows (one episode alone, a block's head): a view instead of an index copy
    rows: slice | list[int] = slice(lo, hi) if hi - lo == len(live) else live
    gathered = convs(images_uint8[rows])
    features = gathered.new_zeros((images_uint8.shape[0], gathered.shape[1]))
    features[rows] = gathered
    return features


def stage_sizes(image_shape: tuple[int, int], stages) -> list[tuple[int, int]]:
    """Feature-map (H, W) after each encoder stage."""
    h, w = image_shape
    sizes = []
    for _, k, s in stages:
        p = _padding(k, s)
        h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        if min(h, w) < 1:
            raise InvalidInput(
                f"VAE encoder stages {list(stages)} shrink a {image_shape[0]}x{image_shape[1]} "
                "image to nothing; use fewer or smaller-stride stages"
            )
        sizes.append((h, w))
    return sizes


class VAE(nn.Module):
    """Encoder f(.) and decoder of eq. (1); images are grey, H x W, one channel."""

    def __init__(self, image_shape: tuple[int, int], cfg: VAEConfig):
        super().__init__()
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.n_z = cfg.n_z
        self.kl_weight = cfg.kl_weight
        self._nhwc = False
        self._invariant: dict[tuple, bool] = {}  # convs_batch_invariant, per shape, layout, runtime
        self._onnx: Callable[[np.ndarray], np.ndarray] | None = None
        self._onnx_weights = b""  # _weights_digest() of the weights the session was built from
        stages = cfg.encoder
        sizes = stage_sizes(self.image_shape, stages)
        channels = [c for c, _, _ in stages]
        # Output size of each decoder stage: the encoder's input size of the matching stage.
        self._up_sizes = [*reversed(sizes[:-1]), self.image_shape]
        self._bottom = (channels[-1], *sizes[-1])
        flat = channels[-1] * sizes[-1][0] * sizes[-1][1]
        ins = [1, *channels[:-1]]
        self.enc = nn.ModuleList(
            nn.Conv2d(i, o, k, s, _padding(k, s)) for i, (o, k, s) in zip(ins, stages, strict=True)
        )
        self.enc_head = nn.Linear(flat, 2 * cfg.n_z)
        self.dec_head = nn.Linear(cfg.n_z, flat)
        self.dec = nn.ModuleList(
            nn.ConvTranspose2d(o, i, k, s, _padding(k, s))
            for i, (o, k, s) in reversed(list(zip(ins, stages, strict=True)))
        )

    # ------------------------------------------------------------------------------- encoder
    def channels_last(self) -> VAE:
        """Store the encoder's convolutions channels-last (NHWC), the layout oneDNN's CPU kernels
        run fastest on for these few-channel maps (a quarter less encoder time per rollout step).
        The values are the same; a layout change only."""
        self.enc.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # torch's stub
        self._nhwc = True
        return self

    def __getstate__(self) -> dict:
        # An ONNX Runtime session does not pickle: a copy (deepcopy, a process pool) builds its own.
        state = dict(super().__getstate__())
        state["_onnx"], state["_onnx_weights"] = None, b""
        return state

    def _weights_digest(self) -> bytes:
        """sha256 of the convolutions' weights: tells whether a built session still holds
        them, whatever wrote them (an optimiser, ``load_state_dict``, ``.data``, inference mode)."""
        h = hashlib.sha256()
        for p in self.enc.parameters():
            h.update(p.detach().contiguous().numpy().tobytes())
        return h.digest()

    def rollout_convs(self, runtime: str = "torch") -> Convs:
        """The convolutions of :meth:`conv_features` on ``runtime`` (``vae.runtime``), bound to
        the current weights: torch's, or an ONNX Runtime session built from the weights (reused
        while they are unchanged). The engine takes this once, at its start: the VAE is frozen
        while rollouts run (Algorithm 1, step 4), and a check per step would cost more than
        the convolutions of one small image. So weights written after this call reach torch's
        function and not a session already handed out: ask again after changing them."""
        if runtime == "torch":
            return self._features
        if runtime not in ENCODER_RUNTIMES:
            raise InvalidInput(f"encoder runtime must be one of {ENCODER_RUNTIMES}, got {runtime!r}")
        digest = self._weights_digest()
        if getattr(self, "_onnx", None) is None or digest != self._onnx_weights:
            from dualm.common.encoder_runtime import onnx_convs

            self._onnx, self._onnx_weights = onnx_convs(self), digest
        session, shape = self._onnx, self.image_shape
        assert session is not None  # built above

        def convs(images_uint8: Tensor) -> Tensor:
            if torch.is_grad_enabled():
                raise InvalidInput("the onnxruntime encoder has no gradients: train through encode()")
            if images_uint8.dtype != torch.uint8 or tuple(images_uint8.shape[1:]) != shape:
                raise InvalidInput(f"the encoder takes [B, {shape[0]}, {shape[1]}] uint8 images, got "
                                   f"{list(images_uint8.shape)} {images_uint8.dtype}")
            # a view of the engine's image rows, or a gather (already contiguous)
            return torch.from_numpy(session(np.ascontiguousarray(images_uint8.numpy())))

        return convs

    def _features(self, images_uint8: Tensor) -> Tensor:
        """[B, H, W] uint8 -> [B, C*h*w] flattened bottom feature map (NCHW order)."""
        # Scaled in place: one float image batch fewer to allocate and fault in (250x600 x 8
        # images: 4.8 MB; the encoder 7% faster at `paper`, the same bits). With one channel,
        # NCHW and NHWC are the same memory: the convolutions see channels-last input either way.
        x = images_uint8.unsqueeze(1).to(self.enc_head.weight.dtype, copy=True)  # ours to scale
        x.mul_(1.0 / 255.0)
        direct = (self._nhwc and _ONEDNN and torch.backends.mkldnn.enabled and x.is_cpu
                  and x.dtype == torch.float32 and not torch.is_grad_enabled())
        for conv in self.enc:
            y = _onednn_conv(conv, x) if direct else conv(x)
            # in place: the activations need no second buffer (the same bits; at 32 images of
            # 64x160 the allocations cost a quarter of the encoder's time)
            x = F.relu(y, inplace=True)
        return x.flatten(1)

    def encode(self, images_uint8: Tensor) -> tuple[Tensor, Tensor]:
        """[B, H, W] uint8 -> (mu [B, N_z], log sigma^2 [B, N_z])."""
        mu, logvar = self.enc_head(self._features(images_uint8)).chunk(2, dim=1)
        return mu, logvar

    def encode_mean(self, images_uint8: Tensor, live: list[int] | None = None,
                    runtime: str = "torch") -> Tensor:
        """[B, H, W] uint8 -> mu [B, N_z]: z_t as the policy and observation model see it.

        The rollout engine calls this batched under ``torch.inference_mode``; only the mu half of
        the head is computed. ``live``: the rows that matter in a block whose other rows are
        idle -- the convolutions then run on those rows only and the head on the whole block
        (its shape fixed, like every network call of the engine; idle rows get the bias). A
        live row's z is then bit-identical only where :meth:`convs_batch_invariant` holds.
        ``runtime``: what runs the convolutions (``vae.runtime``: ``torch`` or ``onnxruntime``).
        """
        return self.mean_head(self.conv_features(images_uint8, live, runtime))

    def conv_features(self, images_uint8: Tensor, live: list[int] | None = None,
                      runtime: str = "torch") -> Tensor:
        """[B, H, W] uint8 -> [B, C*h*w]: the convolutions of :meth:`encode_mean`, computed for the
        ``live`` rows only when given (sorted, distinct; the others are zeros), on ``runtime``."""
        return live_rows(self.rollout_convs(runtime), images_uint8, live)

    def mean_head(self, features: Tensor) -> Tensor:
        """[B, C*h*w] -> mu [B, N_z]: the mu half of the encoder's head."""
        return self.rollout_head()(features)

    def rollout_head(self) -> Callable[[Tensor], Tensor]:
        """:meth:`mean_head` with its weight and bias views taken once, for a rollout engine
        (``DualModel.rollout_advance`` says why); views, so in-place changes take effect."""
        w, b = self.enc_head.weight[: self.n_z], self.enc_head.bias[: self.n_z]

        def mean_head(features: Tensor) -> Tensor:
            return F.linear(features, w, b)

        return mean_head

    def convs_batch_invariant(self, image_shape: tuple[int, int], block: int, trials: int = 2,
                              runtime: str = "torch") -> bool:
        """Whether every row of the convolutions' output is bit for bit the same at every batch
        size from 1 to ``block`` (random images; the kernel choice depends on shapes, not values).

        oneDNN's channels-last kernels are, and so are ONNX Runtime's (``runtime``; measured:
        every size, both presets); a backend whose blocking depends on the batch size is not,
        and then a block runs whole.
        """
        key = (tuple(image_shape), block, torch.get_num_threads(), self._nhwc, runtime)
        if key not in self._invariant:  # every engine asks; the answer depends on shapes only
            self._invariant[key] = self._check_invariant(image_shape, block, trials, runtime)
        return self._invariant[key]

    def _check_invariant(self, image_shape: tuple[int, int], block: int, trials: int,
                         runtime: str) -> bool:
        g = torch.Generator().manual_seed(0)
        convs = self.rollout_convs(runtime)
        with torch.inference_mode():
            for _ in range(trials):
                images = torch.randint(0, 256, (block, *image_shape), dtype=torch.uint8, generator=g)
                whole = convs(images)
                for n in range(1, block):
                    rows = torch.randperm(block, generator=g)[:n]
                    if not torch.equal(convs(images[rows]), whole[rows]):
                        return False
        return True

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
    def forward(self, images_uint8: Tensor, sample: bool = True) -> tuple[Tensor, Tensor, Tensor]:
        """[B, H, W] uint8 -> (reconstruction [B, H, W], mu [B, N_z], log sigma^2 [B, N_z]).

        The decoder sees a reparameterised sample z = mu + sigma * eps, so gradients reach the
        encoder through the sampling step; ``sample=False`` decodes mu (deterministic scoring).
        """
        mu, logvar = self.encode(images_uint8)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        return self.decode(z), mu, logvar

    def loss(self, images_uint8: Tensor, sample: bool = True) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. (1) averaged over the batch: (total, reconstruction, KL), each a scalar.

        The reconstruction term is the squared L2 distance summed over the image (the Gaussian
        log-likelihood up to constants); summing, not averaging, over pixels keeps the KL term
        from swamping it and collapsing the latent space.
        """
        recon, mu, logvar = self(images_uint8, sample)
        target = images_uint8.to(recon.dtype) * (1.0 / 255.0)
        rec = (recon - target).pow(2).flatten(1).sum(1).mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
        return rec + self.kl_weight * kl, rec, kl
