"""Standardisation of the policy's inputs (s, z, h_sm, h_om), measured on the collected data.

The four parts of the DualM-Control input (Fig. 2) live on very different scales: joint speeds
and contact flags, VAE latents, and LSTM hidden states in (-1, 1) of which some barely move. With
one CMA-ES step size for every weight, a badly scaled input either saturates the first tanh layer
or is ignored. So the bundle stores a per-feature mean and std, measured when the bundle is built
on the random-policy data of Algorithm 1 step 1, and the rollout feeds the policy
``clip((x - mean) / std, -CLIP, CLIP)`` (clipped because evolved walkers visit states the random
policy never did). At its defaults (0, 1) the transform is the identity.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

CLIP = 5.0
"""Standardised inputs are clipped to [-CLIP, CLIP]."""
MIN_STD = 0.05
"""Floor of a feature's std: a near-constant feature (an idle hidden unit) is not blown up."""


class PolicyInputs(nn.Module):
    """Per-feature ``shift`` and ``scale`` of the full DualM input, [N_s + N_z + N_hs + N_ho].

    The "Control with S and O" policy uses the first N_s + N_z entries (its input is a prefix).
    """

    shift: Tensor
    scale: Tensor

    def __init__(self, n_in: int):
        super().__init__()
        self.register_buffer("shift", torch.zeros(n_in))
        self.register_buffer("scale", torch.ones(n_in))

    @property
    def n_in(self) -> int:
        return int(self.shift.shape[0])

    @property
    def measured(self) -> bool:
        """False while the transform is still the identity (an untrained bundle)."""
        return bool((self.shift != 0).any() or (self.scale != 1).any())

    def fit(self, x: Tensor) -> None:
        """Measure mean and std of x [N, n_in] (frames of the collected data)."""
        with torch.no_grad():
            self.shift.copy_(x.mean(0))
            self.scale.copy_(x.std(0).clamp_min(MIN_STD))

    def forward(self, x: Tensor) -> Tensor:
        """x [B, n] (n <= n_in, a prefix of the full input) -> standardised and clipped [B, n]."""
        n = x.shape[-1]
        return ((x - self.shift[:n]) / self.scale[:n]).clamp(-CLIP, CLIP)


def standardised_first_layer(w1: Tensor, b1: Tensor, inputs: PolicyInputs) -> tuple[Tensor, Tensor]:
    """The first layer (W1, b1) of a policy fed raw inputs, rewritten for standardised ones:
    W1 x + b1 = (W1 * scale) x_std + (b1 + W1 shift), exact wherever the clip does not bite.

    So an evolved policy can be continued with ``standardise_inputs`` on, as the same walker
    searched in another metric (an isotropic search perturbs every standardised input alike)."""
    n = w1.shape[1]
    shift, scale = inputs.shift[:n].to(w1.dtype), inputs.scale[:n].to(w1.dtype)
    return w1 * scale, b1 + w1 @ shift
