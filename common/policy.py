"""The evolved policy networks (section III.B) and the flat parameter vector <-> weights mapping.

`DualMPolicy` sees (s, z, h_sm, h_om): state, VAE latent, and the hidden states of the state and
observation models (Fig. 2). `SOPolicy` is the paper's "Control with S and O" ablation: (s, z) only.
Both are two fully connected layers with tanh after each, so actions land in gymnasium's [-1, 1];
``hidden = 0`` makes either one layer, a = tanh(W x + b): the linear controller World Models
evolves with CMA-ES (Ha & Schmidhuber 2018; a deviation from the paper's two layers). ``skip``
adds a linear path to the two layers, a = tanh(W2 tanh(W1 x + b1) + b2 + Ws x): with W2 = 0 it
is a linear policy exactly, so a walker evolved as one can grow a hidden layer without changing
(``widened_linear``; a deviation too).

CMA-ES works on a flat float vector; the layout is [W1 (hidden x n_in, row-major), b1, W2 (4 x hidden),
b2], then Ws (4 x n_in) for a ``skip`` policy; [W (4 x n_in), b] for a linear policy (stored as
W1, b1 with W2, b2 empty); a ``gated`` policy (``base_gait``) appends its gate, Wg (n_in) and bg.
An ``expert_gate`` policy of H units is that layout twice, the first and the second expert (block
X), then its gate on z (block G): Gw1 (H x n_z), Gb1 (H), Gw2 (H), Gb2 (1). A ``clock`` policy
reads two inputs more, last: the phase of the episode's step (``clock_inputs``). A ``symmetric``
policy's vector holds only leg 1's rows of each layer (W1 and b1 for the first half of the
hidden units, or for leg 1's two actions in a linear policy; W2 and b2 for leg 1's actions);
``unflatten`` mirrors them into the rest (``mirror_inputs``).
Many
candidates are evaluated at once as a batch of weight sets (``BatchedWeights``), one per rollout
slot.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from dualm.common.config import POLICY_BLOCKS, ConfigError, PolicyConfig, Preset, parse_block_sigma
from dualm.common.spaces import N_ACTION, N_CLOCK, N_LIDAR, N_STATE


@dataclass(frozen=True)
class PolicyShape:
    """Sizes of one policy network; derived from the policy config and the bundle's sizes."""

    kind: str
    n_in: int
    hidden: int
    n_out: int = N_ACTION
    lidar: bool = False
    """The last N_LIDAR inputs are gymnasium's lidar values (``PolicyConfig.lidar``)."""
    skip: bool = False
    """A linear path Ws x from the inputs to the actions beside the hidden layer
    (``PolicyConfig.skip``)."""
    gate: bool = False
    """A gate g = sigmoid(Wg x + bg) between the policy and the base gait (``base_gait =
    "gated"``): n_in + 1 more parameters, last in the flat vector."""
    expert_gate: int = 0
    """Tanh units of the gate between two experts of this shape (``PolicyConfig.expert_gate``;
    0: one policy)."""
    n_z: int = 0
    """Latents the expert gate reads: inputs N_STATE .. N_STATE + n_z, z in Fig. 2's order."""
    clock_period: int = 0
    """T > 0: the last N_CLOCK inputs are the clock, ``clock_inputs(t, T)``
    (``PolicyConfig.clock_period``)."""
    symmetric: bool = False
    """Mirror-symmetric between the legs (``PolicyConfig.symmetric``): the flat vector holds
    leg 1's half of each layer and ``unflatten`` mirrors it into leg 2's."""
    pd: bool = False
    """The outputs are target joint angles, turned into torques by ``pd_torques``
    (``PolicyConfig.action_space = "pd"``)."""

    def __post_init__(self) -> None:
        if self.skip and self.hidden == 0:
            raise ValueError("a skip path needs a hidden layer (a linear policy is its own)")
        if self.symmetric and (self.hidden % 2 or self.skip or self.gate or self.expert_gate):
            raise ValueError("a symmetric policy needs an even hidden width and no skip path, "
                             "gate or expert gate")
        if self.expert_gate and (self.gate or self.n_z <= 0):
            raise ValueError("an expert gate needs n_z > 0 and no base-gait gate")

    @property
    def expert(self) -> PolicyShape:
        """One expert's shape: this one without the expert gate."""
        return dataclasses.replace(self, expert_gate=0) if self.expert_gate else self

    @property
    def linear(self) -> bool:
        """No hidden layer: a = tanh(W x + b) (``PolicyConfig.hidden = 0``)."""
        return self.hidden == 0

    @property
    def first_width(self) -> int:
        """Rows of W1: the hidden layer's width, or the actions' for a linear policy."""
        return self.n_out if self.linear else self.hidden

    @property
    def n_params(self) -> int:
        return sum(block_sizes(self).values())

    @property
    def uses_hidden_states(self) -> bool:
        return self.kind == "dualm"


def policy_shape(policy: PolicyConfig, preset: Preset) -> PolicyShape:
    """Input size N_s + N_z (+ N_hs + N_ho for DualM-Control), section III.B (+ the lidar)."""
    n_in = N_STATE + preset.vae.n_z
    if policy.kind == "dualm":
        n_in += preset.models.state_hidden + preset.models.obs_hidden
    if policy.lidar:
        n_in += N_LIDAR
    if policy.clock_period:
        n_in += N_CLOCK
    return PolicyShape(kind=policy.kind, n_in=n_in, hidden=policy.hidden, lidar=policy.lidar,
                       skip=policy.skip, gate=policy.base_gait == "gated",
                       expert_gate=policy.expert_gate, n_z=preset.vae.n_z,
                       clock_period=policy.clock_period, symmetric=policy.symmetric,
                       pd=policy.action_space == "pd")


PD_ANGLES = np.array([4, 6, 9, 11])
"""The state's joint angles, in the actions' order (hip 1, knee 1, hip 2, knee 2; each leg's
first and third value, ``LEG_STATE``); each joint's normalised speed follows its angle."""
PD_MID = np.array([0.4, 0.6, -0.4, 0.6], np.float32)
"""The pose of a zero output, in the state's units (gymnasium's hips move in [-0.8, 1.1] rad, its
knees in [-1.6, -0.1] rad, which the state reports 1.0 higher): one leg forward, one back, knees
bent. The walker stands in it (a pose with the legs together tips over within 80-240 steps on
flat ground, under every gain tried), so CMA-ES starts from a walker that stands, not one that
folds up."""
PD_HALF = np.asarray(1.2, np.float32)
"""Target angle per unit of output, the same for every joint: the targets span mid +- 1.2 rad,
which covers the whole range of hip 1 and both knees (a target past a limit presses the joint
against it) and hip 2's from its back limit to 0.8 of its forward 1.1 rad (its mid is the
back-leg pose, -0.4)."""
PD_KP = np.asarray(2.0, np.float32)
"""Torque command per radian short of the target: half a radian off asks for full torque."""
PD_KD = np.asarray(0.5, np.float32)
"""Torque command per unit of normalised joint speed (the state's speed: 1 is the motor's
top speed), against the motion: it damps the overshoot a pure P loop would swing through.
These two are the quiet pair of those tried on the mid pose (P 2-8, D 0.5-1, gymnasium's flat
course): with them a zero policy stands on all 64 test terrains, 0 falls, 0.8 units of creep
in 2,000 steps. With P 4 it drifts and falls in 47% of the 64 test episodes (2 of 4 flat
courses), and P 4 / D 1 makes the motors chatter, which shuffles the walker 7-12 units forward
in 2,000 steps: a gait of the loop, not the policy."""


def pd_torques(targets: np.ndarray | torch.Tensor, s: np.ndarray | torch.Tensor):
    """(..., 4) torque commands, in [-1, 1], of the PD loop that drives each joint towards
    ``PD_MID + PD_HALF * target`` (``targets``: (..., 4), the policy's outputs, in [-1, 1]) from
    the joint angles and speeds in the state ``s`` (..., N_STATE). Both numpy arrays or both
    torch tensors, float32 (the result's dtype); elementwise and one operation at a time, so a
    row's torques are the same bits in any batch, from either library."""
    if isinstance(targets, torch.Tensor) != isinstance(s, torch.Tensor):
        raise TypeError("pd_torques needs targets and state from the same library")
    lib = torch if isinstance(targets, torch.Tensor) else np
    idx, mid, half, kp, kd = _PD_TORCH if lib is torch else _PD_NUMPY
    angle, speed = s[..., idx], s[..., idx + 1]
    goal = mid + half * targets
    u = kp * (goal - angle) - kd * speed
    return lib.clip(u, -1.0, 1.0)


_PD_NUMPY = (PD_ANGLES, PD_MID, PD_HALF, PD_KP, PD_KD)
_PD_TORCH = tuple(torch.from_numpy(a) for a in _PD_NUMPY)
"""The loop's constants for each library, made once (the engine calls it every step)."""


def clock_inputs(t: int, period: int) -> tuple[float, float]:
    """(sin, cos) of 2 pi t / T: the clock a ``clock_period`` policy reads at env step ``t``.
    The phase is taken from t mod T, so it is as exact at step 1,999 as at step 1."""
    phase = 2.0 * math.pi * (t % period) / period
    return math.sin(phase), math.cos(phase)


def block_sizes(shape: PolicyShape) -> dict[str, int]:
    """Entries of each block of the flat vector, in its order (a linear policy's W and b are its
    W1 and b1; blocks a shape lacks are absent)."""
    h, n_in, n_out = shape.hidden, shape.n_in, shape.n_out
    half = 2 if shape.symmetric else 1  # a symmetric policy stores leg 1's half of each layer
    sizes = {"W1": shape.first_width // half * n_in, "b1": shape.first_width // half}
    if not shape.linear:
        sizes.update(W2=n_out // half * h, b2=n_out // half)
    if shape.skip:
        sizes["Ws"] = n_out * n_in
    if shape.gate:
        sizes.update(Wg=n_in, bg=1)
    if shape.expert_gate:
        g = shape.expert_gate
        sizes.update(X=sum(sizes.values()), G=g * shape.n_z + 2 * g + 1)
    return sizes


class ExpertGate(NamedTuple):
    """The gate of an ``expert_gate`` policy: logit = Gw2 . tanh(Gw1 z + Gb1) + Gb2; the second
    expert acts where the logit is above 0."""

    w1: np.ndarray  # (H, n_z)
    b1: np.ndarray  # (H,)
    w2: np.ndarray  # (H,)
    b2: np.ndarray  # (1,)

    def logit(self, z: np.ndarray) -> float:
        return float(self.w2 @ np.tanh(self.w1 @ z + self.b1) + self.b2[0])


def split_experts(params: np.ndarray, shape: PolicyShape) -> tuple[np.ndarray, np.ndarray, ExpertGate]:
    """(first expert, second expert, gate) of an ``expert_gate`` policy's flat vector."""
    if not shape.expert_gate:
        raise ValueError("split_experts needs an expert-gate shape (PolicyConfig.expert_gate)")
    p = check_params(params, shape)
    n, g, nz = shape.expert.n_params, shape.expert_gate, shape.n_z
    gate = p[2 * n:]
    return p[:n], p[n:2 * n], ExpertGate(gate[:g * nz].reshape(g, nz), gate[g * nz:g * nz + g],
                                         gate[g * nz + g:g * nz + 2 * g], gate[-1:])


def join_experts(first: np.ndarray, second: np.ndarray, gate: ExpertGate,
                 shape: PolicyShape) -> np.ndarray:
    """The flat vector of an ``expert_gate`` policy from its parts (``split_experts``' inverse)."""
    if not shape.expert_gate:
        raise ValueError("join_experts needs an expert-gate shape (PolicyConfig.expert_gate)")
    g, nz = shape.expert_gate, shape.n_z
    want = {"w1": (g, nz), "b1": (g,), "w2": (g,), "b2": (1,)}
    for name, size in want.items():
        if np.shape(getattr(gate, name)) != size:
            raise ValueError(f"the gate's {name} must have shape {size}, got "
                             f"{np.shape(getattr(gate, name))}")
    parts = [check_params(first, shape.expert), check_params(second, shape.expert),
             *(np.ravel(np.asarray(v, np.float32)) for v in gate)]
    return check_params(np.concatenate(parts), shape)


def fan_in_scales(shape: PolicyShape) -> np.ndarray:
    """Per-parameter 1 / sqrt(fan-in) in the flat layout: W1 and b1 get 1/sqrt(n_in), W2 and b2
    1/sqrt(hidden) (``EvolutionConfig.init_scale = "fan_in"``); a linear policy's W and b, a
    skip policy's Ws and a gate's Wg and bg get 1/sqrt(n_in)."""
    if shape.expert_gate:  # each expert as one policy; the gate reads the n_z latents
        one = fan_in_scales(shape.expert)
        return np.concatenate([one, one, np.full(block_sizes(shape)["G"], 1.0 / np.sqrt(shape.n_z))])
    fan_in = {"W1": shape.n_in, "b1": shape.n_in, "W2": shape.hidden, "b2": shape.hidden,
              "Ws": shape.n_in, "Wg": shape.n_in, "bg": shape.n_in}
    return np.concatenate([np.full(n, 1.0 / np.sqrt(fan_in[b])) for b, n in block_sizes(shape).items()])


def initial_stds(shape: PolicyShape, init_scale: str, block_sigma: str) -> np.ndarray | None:
    """Per-parameter multipliers of sigma0 (pycma's ``CMA_stds``): ``fan_in_scales`` for
    ``init_scale = "fan_in"``, times ``block_sigma``'s factor per block; None for ``uniform``
    without factors (the paper's single sigma0). ConfigError for a block this policy does not
    have."""
    factors = parse_block_sigma(block_sigma)
    sizes = block_sizes(shape)
    missing = [b for b in POLICY_BLOCKS if b in factors and b not in sizes]
    if missing:
        raise ConfigError(f"evolution.block_sigma names {', '.join(missing)}, which this policy "
                          f"does not have (it has {', '.join(sizes)}; W2 and b2 need a hidden "
                          "layer, Ws --policy-skip on, Wg and bg --base-gait gated, X and G "
                          "--expert-gate)")
    if init_scale != "fan_in" and not factors:
        return None
    base = fan_in_scales(shape) if init_scale == "fan_in" else np.ones(shape.n_params)
    return base * np.concatenate([np.full(n, factors.get(b, 1.0)) for b, n in sizes.items()])


def policy_param_count(policy: PolicyConfig, preset_or_bundle) -> int:
    preset = getattr(preset_or_bundle, "preset", preset_or_bundle)
    return policy_shape(policy, preset).n_params


_NO_SKIP = np.empty((0, 0), np.float32)
_NO_SKIP.flags.writeable = False
_NO_GATE = np.empty(0, np.float32)
_NO_GATE.flags.writeable = False


class PolicyWeights(NamedTuple):
    """One policy's weights: W1 (hidden, n_in), b1 (hidden,), W2 (n_out, hidden), b2 (n_out,)
    and Ws (n_out, n_in) for a skip policy (else empty); for a linear policy W1 (n_out, n_in),
    b1 (n_out,) and W2, b2, Ws empty; Wg (n_in,) and bg (1,) for a gated one (else empty)."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    ws: np.ndarray = _NO_SKIP
    wg: np.ndarray = _NO_GATE
    bg: np.ndarray = _NO_GATE


def check_params(params: np.ndarray, shape: PolicyShape) -> np.ndarray:
    """A finite float32 vector of the right length, or ValueError saying what is wrong."""
    arr = np.asarray(params)
    if arr.ndim != 1 or arr.shape[0] != shape.n_params:
        raise ValueError(
            f"policy parameter vector must have length {shape.n_params} for the {shape.kind} "
            f"policy, got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"policy parameter vector has {int((~np.isfinite(arr)).sum())} non-finite values")
    return arr.astype(np.float32, copy=False)


def unflatten(params: np.ndarray, shape: PolicyShape) -> PolicyWeights:
    if shape.expert_gate:  # two policies and a gate: see split_experts
        raise ValueError("unflatten takes one policy; an expert-gate policy splits with split_experts")
    p = check_params(params, shape)
    sizes = block_sizes(shape)
    block = dict(zip(sizes, np.split(p, np.cumsum(list(sizes.values()))[:-1]), strict=True))
    if shape.symmetric:
        return _mirrored(block, shape)
    n_in, n_out, f = shape.n_in, shape.n_out, shape.first_width
    empty = p[:0]
    return PolicyWeights(
        block["W1"].reshape(f, n_in), block["b1"],
        block["W2"].reshape(n_out, shape.hidden) if "W2" in block else empty.reshape(0, 0),
        block.get("b2", empty),
        block["Ws"].reshape(n_out, n_in) if "Ws" in block else _NO_SKIP,
        block.get("Wg", _NO_GATE), block.get("bg", _NO_GATE))


LEG_STATE = (slice(4, 9), slice(9, 14))
"""Each leg's state values (hip angle and speed, knee angle and speed, foot contact; gymnasium's
order, ``common/env.py``); actions [0, 1] and [2, 3] are the same leg's hip and knee."""


def mirror_inputs(shape: PolicyShape) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) of the input mirror M: (M x)[i] = sign[i] x[perm[i]]. It swaps the legs'
    state values and moves the clock half a period on (sin, cos -> -sin, -cos); the hull, the
    latents, the hidden states and the lidar are their own mirror. M M = I."""
    index = np.arange(shape.n_in)
    perm, sign = index.copy(), np.ones(shape.n_in, np.float32)
    first, second = LEG_STATE
    perm[first], perm[second] = index[second], index[first]
    if shape.clock_period:
        sign[-N_CLOCK:] = -1.0
    return perm, sign


def _mirrored(block: dict[str, np.ndarray], shape: PolicyShape) -> PolicyWeights:
    """A symmetric policy's full weights from leg 1's halves. Leg 2's rows read the mirrored
    inputs: W_2 = W_1 M (columns permuted and signed). With a hidden layer its units come in
    pairs, unit j + h/2 the mirror of unit j, so the hidden state mirrors by swapping halves
    (M_h), and leg 2's output rows are leg 1's with their columns swapped so: then a(M x) =
    M_a a(x), M_a swapping the legs' actions."""
    perm, sign = mirror_inputs(shape)
    n_in, f = shape.n_in, shape.first_width // 2
    w1 = block["W1"].reshape(f, n_in)
    w1 = np.concatenate([w1, w1[:, perm] * sign])
    b1 = np.concatenate([block["b1"], block["b1"]])
    if shape.linear:
        empty = b1[:0]
        return PolicyWeights(w1, b1, empty.reshape(0, 0), empty)
    h = shape.hidden
    w2 = block["W2"].reshape(shape.n_out // 2, h)
    swap = np.r_[h // 2:h, 0:h // 2]
    return PolicyWeights(w1, b1, np.concatenate([w2, w2[:, swap]]),
                         np.concatenate([block["b2"], block["b2"]]))


def flatten(weights: PolicyWeights) -> np.ndarray:
    return np.concatenate([np.ravel(w) for w in weights]).astype(np.float32)


def widened_linear(linear: np.ndarray, shape: PolicyShape, seed: int = 0) -> np.ndarray:
    """A ``skip`` policy of ``shape`` that acts as the linear policy ``linear`` does: Ws and b2
    are its W and b, W2 = 0. W1 is drawn N(0, 1 / n_in) (b1 = 0) so that the hidden units start
    in tanh's working range: then a sample's change of W2 moves the actions at first order,
    where a zero W1 would leave the hidden layer constant and give W2 no signal."""
    if not shape.skip:  # (a skip shape is never symmetric: PolicyShape refuses it)
        raise ValueError("widened_linear needs a skip shape (PolicyConfig.skip)")
    lin = unflatten(linear, dataclasses.replace(shape, hidden=0, skip=False))
    rng = np.random.default_rng(seed)
    w1 = (rng.standard_normal((shape.hidden, shape.n_in)) / np.sqrt(shape.n_in)).astype(np.float32)
    return flatten(PolicyWeights(w1, np.zeros(shape.hidden, np.float32),
                                 np.zeros((shape.n_out, shape.hidden), np.float32), lin.b1, lin.w1))


def with_gate(params: np.ndarray, shape: PolicyShape, bias: float) -> np.ndarray:
    """A ``gate`` policy of ``shape`` whose own weights are ``params`` (the same shape without
    the gate), with Wg = 0 and bg = ``bias``: the gait's share is sigmoid(bias) everywhere, e.g.
    0.018 at -4, which a sample's change of Wg can open where the inputs call for it."""
    if not shape.gate:
        raise ValueError("with_gate needs a gate shape (PolicyConfig.base_gait 'gated')")
    if not np.isfinite(bias):
        raise ValueError(f"the gate's bias must be a finite number, got {bias}")
    core = check_params(params, dataclasses.replace(shape, gate=False))
    return np.concatenate([core, np.zeros(shape.n_in, np.float32), np.array([bias], np.float32)])


def with_lidar(params: np.ndarray, shape: PolicyShape) -> np.ndarray:
    """A policy of ``shape`` (``lidar``) that acts as ``params`` does, the same shape without the
    lidar: zero weights on the N_LIDAR lidar inputs, so an evolved walker can carry on with exact
    sight and selection decides what the rays are worth. The clock, if any, stays last."""
    if not shape.lidar:
        raise ValueError("with_lidar needs a lidar shape (PolicyConfig.lidar)")
    narrow = dataclasses.replace(shape, lidar=False, n_in=shape.n_in - N_LIDAR)
    at = shape.n_in - N_LIDAR - (N_CLOCK if shape.clock_period else 0)
    return _with_zero_inputs(params, narrow, at, N_LIDAR)


def with_clock(params: np.ndarray, shape: PolicyShape) -> np.ndarray:
    """A policy of ``shape`` (``clock_period``) that acts as ``params`` does, the same shape
    without the clock: zero weights on the N_CLOCK clock inputs, so an evolved walker can carry on
    with a clock and selection decides what it is worth."""
    if not shape.clock_period:
        raise ValueError("with_clock needs a clock shape (PolicyConfig.clock_period)")
    narrow = dataclasses.replace(shape, clock_period=0, n_in=shape.n_in - N_CLOCK)
    return _with_zero_inputs(params, narrow, narrow.n_in, N_CLOCK)


def _with_zero_inputs(params: np.ndarray, narrow: PolicyShape, at: int, n_new: int) -> np.ndarray:
    """``params`` of ``narrow`` with ``n_new`` zero input columns inserted before column ``at``
    of every matrix that reads the inputs (W1, Ws, Wg)."""
    if narrow.symmetric:  # flatten writes full layers, which a symmetric vector does not hold
        raise ValueError("new inputs for a symmetric policy are not supported")
    w = unflatten(params, narrow)

    def wider(m: np.ndarray) -> np.ndarray:
        return np.insert(m, [at] * n_new, 0.0, axis=-1).astype(np.float32)

    return flatten(w._replace(w1=wider(w.w1), ws=wider(w.ws) if narrow.skip else w.ws,
                              wg=wider(w.wg) if narrow.gate else w.wg))


def standardised_weights(w: PolicyWeights, shape: PolicyShape, inputs) -> PolicyWeights:
    """A policy fed raw inputs, rewritten for standardised ones (``PolicyInputs``): every matrix
    that reads the inputs absorbs their shift and scale into the bias added after it, W1 into b1,
    a skip path's Ws into b2, a gate's Wg into bg (``standardised_first_layer`` for each)."""
    from dualm.common.policy_inputs import standardised_first_layer

    def rewrite(m: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m2, b2 = standardised_first_layer(torch.from_numpy(m), torch.from_numpy(bias), inputs)
        return m2.numpy(), b2.numpy()

    w1, b1 = rewrite(w.w1, w.b1)
    w = w._replace(w1=w1, b1=b1)
    if shape.skip:
        ws, b2 = rewrite(w.ws, w.b2)
        w = w._replace(ws=ws, b2=b2)
    if shape.gate:
        wg, bg = rewrite(w.wg[None, :], w.bg)
        w = w._replace(wg=wg[0], bg=bg)
    return w


class DualMPolicy:
    """Two FC layers with tanh after each, on (s, z, h_sm, h_om): 90 -> 32 -> 4, 3,044 parameters."""

    kind = "dualm"

    def __init__(self, shape: PolicyShape, params: np.ndarray):
        if shape.kind != self.kind:
            raise ValueError(f"{type(self).__name__} needs a {self.kind!r} shape, got {shape.kind!r}")
        if shape.gate:  # its action mixes in the gait's, which only the engine runs
            raise ValueError("a gated policy acts through the engine (its gait runs per slot); "
                             "the single policy has no gait")
        self.shape = shape
        self.second: DualMPolicy | None = None
        self.expert_gate: ExpertGate | None = None
        if shape.expert_gate:
            first, second, self.expert_gate = split_experts(params, shape)
            self.second = type(self)(shape.expert, second)
            params, shape = first, shape.expert
        self.weights = unflatten(params, shape)

    def inputs(self, s, z, h_sm, h_om) -> np.ndarray:
        """(N_s + N_z + N_hs + N_ho,) input vector, in the order of Fig. 2."""
        return np.concatenate([s, z, h_sm, h_om]).astype(np.float32)

    def act(self, s, z, h_sm=None, h_om=None, lidar=None, t: int | None = None) -> np.ndarray:
        """``lidar``: float[10], for (and only for) a ``lidar`` shape; ``t``: the episode's env
        step, for (and only for) a ``clock`` shape."""
        if (lidar is not None) != self.shape.lidar:
            raise ValueError(f"this policy {'needs' if self.shape.lidar else 'takes no'} lidar values")
        period = self.shape.clock_period
        if t is None and period:
            raise ValueError("this policy has a clock: it needs the episode's step t")
        if t is not None and not period:
            raise ValueError("this policy has no clock (clock_period 0): give it no step t")
        x = self.inputs(s, z, h_sm, h_om)
        if lidar is not None:
            x = np.concatenate([x, np.asarray(lidar, np.float32)])
        if t is not None:
            x = np.concatenate([x, np.asarray(clock_inputs(t, period), np.float32)])
        gate = self.expert_gate
        if self.second is not None and gate is not None and gate.logit(np.asarray(z, np.float32)) > 0:
            a = self.second.act_on(x)
        else:
            a = self.act_on(x)
        return pd_torques(a, np.asarray(s, np.float32)) if self.shape.pd else a

    def act_on(self, x: np.ndarray) -> np.ndarray:
        """The action for the whole input vector x (``inputs``, then the lidar, then the clock)."""
        w = self.weights
        first = np.tanh(w.w1 @ x + w.b1)
        if self.shape.linear:
            return first
        pre = w.w2 @ first + w.b2
        if self.shape.skip:
            pre += w.ws @ x
        return np.tanh(pre)


class SOPolicy(DualMPolicy):
    """The "Control with S and O" ablation: the same two layers on (s, z) only, 30 -> 32 -> 4."""

    kind = "so"

    def inputs(self, s, z, h_sm=None, h_om=None) -> np.ndarray:
        return np.concatenate([s, z]).astype(np.float32)


def make_policy(shape: PolicyShape, params: np.ndarray) -> DualMPolicy:
    return (DualMPolicy if shape.kind == "dualm" else SOPolicy)(shape, params)


class BatchedWeights:
    """Weights of R policies (one per rollout slot) stacked for one batched matmul per layer.

    ``forward(x[R, n_in]) -> actions[R, n_out]``; row r uses slot r's candidate. Each row is an
    independent small matmul (``torch.baddbmm``), so a row's result does not depend on the others.
    """

    def __init__(self, shape: PolicyShape, rows: int):
        self.shape = shape
        self.second = BatchedWeights(shape.expert, rows) if shape.expert_gate else None
        g, nz = shape.expert_gate, shape.n_z
        self.gw1 = torch.zeros(rows, g, nz)  # the expert gate's layers (empty without one)
        self.gb1 = torch.zeros(rows, g, 1)
        self.gw2 = torch.zeros(rows, 1, g)
        self.gb2 = torch.zeros(rows, 1, 1)
        h, n_in, n_out = shape.hidden, shape.n_in, shape.n_out
        self.w1 = torch.zeros(rows, shape.first_width, n_in)
        self.b1 = torch.zeros(rows, shape.first_width, 1)
        self.w2 = torch.zeros(rows, n_out, h)
        self.b2 = torch.zeros(rows, n_out, 1)
        self.ws = torch.zeros(rows, n_out, n_in if shape.skip else 0)
        self.wg = torch.zeros(rows, 1, n_in if shape.gate else 0)
        self.bg = torch.zeros(rows, 1, 1)

    def load(self, row: int, params: np.ndarray) -> None:
        if self.second is not None:
            first, second, gate = split_experts(params, self.shape)
            self.second.load(row, second)
            self.gw1[row] = torch.from_numpy(gate.w1)
            self.gb1[row, :, 0] = torch.from_numpy(gate.b1)
            self.gw2[row, 0] = torch.from_numpy(gate.w2)
            self.gb2[row, 0, 0] = float(gate.b2[0])
            params = first
        w = unflatten(params, self.shape.expert)
        self.w1[row] = torch.from_numpy(w.w1)
        self.b1[row, :, 0] = torch.from_numpy(w.b1)
        if not self.shape.linear:
            self.w2[row] = torch.from_numpy(w.w2)
            self.b2[row, :, 0] = torch.from_numpy(w.b2)
        if self.shape.skip:
            self.ws[row] = torch.from_numpy(w.ws)
        if self.shape.gate:
            self.wg[row, 0] = torch.from_numpy(w.wg)
            self.bg[row, 0, 0] = float(w.bg[0])

    def forward(self, x: torch.Tensor, rows: slice) -> torch.Tensor:
        """x: (R', n_in) for the slots ``rows`` -> (R', n_out) actions in [-1, 1]."""
        a = self._expert_forward(x, rows)
        if self.second is None:
            return a
        return torch.where(self.second_chosen(x, rows).unsqueeze(1), self.second.forward(x, rows), a)

    def second_chosen(self, x: torch.Tensor, rows: slice) -> torch.Tensor:
        """(R',) bool: the rows whose expert gate hands the action to the second expert."""
        z = x[:, N_STATE:N_STATE + self.shape.n_z].unsqueeze(-1)
        hidden = torch.tanh(torch.baddbmm(self.gb1[rows], self.gw1[rows], z))
        return torch.baddbmm(self.gb2[rows], self.gw2[rows], hidden).view(-1) > 0.0

    def _expert_forward(self, x: torch.Tensor, rows: slice) -> torch.Tensor:
        column = x.unsqueeze(-1)
        first = torch.tanh(torch.baddbmm(self.b1[rows], self.w1[rows], column))
        if self.shape.linear:
            return first.squeeze(-1)
        out = torch.baddbmm(self.b2[rows], self.w2[rows], first)
        if self.shape.skip:
            out = torch.baddbmm(out, self.ws[rows], column)
        return torch.tanh(out).squeeze(-1)

    def gate(self, x: torch.Tensor, rows: slice) -> torch.Tensor:
        """x: (R', n_in) -> (R',) the share g = sigmoid(Wg x + bg) of the base gait in each row's
        action (a ``gate`` shape only)."""
        assert self.shape.gate
        return torch.sigmoid(torch.baddbmm(self.bg[rows], self.wg[rows], x.unsqueeze(-1))).view(-1)
