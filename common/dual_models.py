"""The dual models of section III.A: the state model P_sm (eq. (2)) and the observation model P_om
(eq. (3)), each an LSTM on (x_t, a_t) with a linear head that predicts x_{t+1}.

Both share :class:`DualModel`. Training uses the sequence form (``forward``, one ``nn.LSTM`` call
over a truncated window); rollouts use the one-step form (``step``), which applies the same LSTM
weights with the LSTM cell's equations, so the two agree (tested) and the policy can read the
hidden state h_t after every step (Fig. 2).

Hidden states are passed as ``(h, c)``, each ``[B, hidden]`` (no layer axis).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor, nn

from dualm.common.config import DualModelConfig

HiddenState = tuple[Tensor, Tensor]
"""(h [B, hidden], c [B, hidden])."""


class DualModel(nn.Module):
    """LSTM on (x_t, a_t) -> prediction of x_{t+1}.

    The head predicts the change x_{t+1} - x_t in units of its training-set spread
    (``delta_scale``), and the input is standardised (``x_shift``, ``x_scale``): consecutive states
    and latents differ little, so a residual head starts close to the "next = current" predictor
    and learns the correction. The three buffers are set from the training data and saved with the
    weights; at their defaults (0, 1, 1) the model is a plain LSTM.
    """

    x_shift: Tensor
    x_scale: Tensor
    delta_scale: Tensor

    def __init__(self, n_x: int, n_action: int, hidden: int):
        super().__init__()
        self.n_x, self.n_action, self.hidden = n_x, n_action, hidden
        self.lstm = nn.LSTM(n_x + n_action, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_x)
        self.register_buffer("x_shift", torch.zeros(n_x))
        self.register_buffer("x_scale", torch.ones(n_x))
        self.register_buffer("delta_scale", torch.ones(n_x))

    def set_normalisation(self, x: Tensor, x_next: Tensor) -> None:
        """Standardise inputs and outputs from training pairs x [N, n_x] -> x_next [N, n_x]."""
        with torch.no_grad():
            self.x_shift.copy_(x.mean(0))
            self.x_scale.copy_(x.std(0).clamp_min(1e-3))
            self.delta_scale.copy_((x_next - x).std(0).clamp_min(1e-4))

    def initial_state(self, batch: int) -> HiddenState:
        """Zero (h, c), each [batch, hidden]: the state at the start of an episode."""
        w = self.head.weight
        zeros = torch.zeros(batch, self.hidden, dtype=w.dtype, device=w.device)
        return zeros, zeros.clone()

    def _inputs(self, x: Tensor, a: Tensor) -> Tensor:
        return _lstm_inputs(x, a, self.x_shift, self.x_scale)

    def forward(
        self, x: Tensor, a: Tensor, hc: HiddenState | None = None
    ) -> tuple[Tensor, HiddenState]:
        """Sequence form: x [B, T, n_x], a [B, T, n_action], hc or None (zeros)
        -> (prediction of x_{t+1} [B, T, n_x], final (h, c))."""
        state = None if hc is None else (hc[0].unsqueeze(0), hc[1].unsqueeze(0))
        out, (h, c) = self.lstm(self._inputs(x, a), state)
        return x + self.head(out) * self.delta_scale, (h.squeeze(0), c.squeeze(0))

    def step(self, x: Tensor, a: Tensor, hc: HiddenState) -> tuple[Tensor, HiddenState]:
        """One-step form: x [B, n_x], a [B, n_action], (h, c) -> (prediction [B, n_x], (h', c'))."""
        h, c = self.advance(x, a, hc)
        return x + self.head(h) * self.delta_scale, (h, c)

    def advance(self, x: Tensor, a: Tensor, hc: HiddenState) -> HiddenState:
        """The recurrent update alone: (h, c) -> (h', c'), each [B, hidden].

        The LSTM cell on ``self.lstm``'s own weights (gate order i, f, g, o, as ``nn.LSTM``
        stores them); no sequence machinery per step. Rollouts call this: the policy reads the
        hidden state, not the prediction (Fig. 2). ``torch.lstm_cell`` is ATen's cell: the LSTM
        equations (gates = W_ih x + b_ih + W_hh h + b_hh; c' = s(f) c + s(i) tanh(g);
        h' = s(o) tanh(c')) in one call instead of a dozen from Python, bit for bit the same as
        writing them out (``tests/test_dual_models.py``).
        """
        return self.rollout_advance()(x, a, hc)

    def rollout_advance(self) -> Callable[[Tensor, Tensor, HiddenState], HiddenState]:
        """:meth:`advance` with this model's tensors looked up once, for a rollout engine, which
        binds it at start (as it binds the encoder): the same ops and bits, without the dozen
        module look-ups per call that cost a third of a block's cell time. The bound tensors
        are the parameters themselves, so in-place changes to them still take effect."""
        lstm = self.lstm
        w_ih, b_ih, w_hh, b_hh = (cast(Tensor, getattr(lstm, n)) for n in (
            "weight_ih_l0", "bias_ih_l0", "weight_hh_l0", "bias_hh_l0"))
        shift, scale = self.x_shift, self.x_scale

        def advance(x: Tensor, a: Tensor, hc: HiddenState) -> HiddenState:
            h, c = torch.lstm_cell(_lstm_inputs(x, a, shift, scale), hc, w_ih, w_hh, b_ih, b_hh)
            return h, c

        return advance


def _lstm_inputs(x: Tensor, a: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """The LSTM's input: x standardised by the training pairs' statistics, then the action."""
    return torch.cat([(x - shift) / scale, a], dim=-1)


class StateModel(DualModel):
    """P_sm^theta(s_{t+1} | s_t, a_t, h_t^sm), eq. (2): N_s = 14 state values, hidden N_hs."""

    def __init__(self, n_state: int, n_action: int, cfg: DualModelConfig):
        super().__init__(n_state, n_action, cfg.state_hidden)


class ObservationModel(DualModel):
    """P_om^psi(z_{t+1} | z_t, a_t, h_t^om), eq. (3): N_z latents of the VAE, hidden N_ho."""

    def __init__(self, n_z: int, n_action: int, cfg: DualModelConfig):
        super().__init__(n_z, n_action, cfg.obs_hidden)


def squared_error(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Eqs. (2)/(3): squared L2 distance per step, summed over features, mean over (masked) steps.

    pred, target [B, T, n]; mask [B, T] bool (True where the step is real, not padding).
    """
    per_step = (pred - target).pow(2).sum(-1)
    if mask is None:
        return per_step.mean()
    return (per_step * mask).sum() / mask.sum().clamp_min(1)
