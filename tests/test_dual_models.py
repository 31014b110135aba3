"""The dual models of eqs. (2)-(3): shapes, sequence == step-by-step, learning, training windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dualm.common.config import DualModelConfig
from dualm.common.dual_models import ObservationModel, StateModel, squared_error
from dualm.pretrain.shards import EpisodeDataset
from dualm.pretrain.train_models import _consecutive_groups, hidden_states_seen, make_windows


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def models():
    cfg = DualModelConfig()
    return StateModel(14, 4, cfg), ObservationModel(16, 4, cfg)


def test_shapes_and_initial_state():
    for model, n, hidden in zip(models(), (14, 16), (28, 32)):
        x, a = torch.randn(3, 7, n), torch.randn(3, 7, 4)
        pred, (h, c) = model(x, a)
        assert pred.shape == (3, 7, n) and h.shape == c.shape == (3, hidden)
        h0, c0 = model.initial_state(5)
        assert h0.shape == c0.shape == (5, hidden) and not h0.any() and not c0.any()
        p1, (h1, c1) = model.step(x[:, 0], a[:, 0], model.initial_state(3))
        assert p1.shape == (3, n) and h1.shape == (3, hidden)


def test_sequence_form_equals_step_by_step():
    torch.manual_seed(0)
    for model in models():
        # Non-trivial normalisation, so the step form must apply it exactly as the sequence form.
        x = torch.randn(4, 12, model.n_x) * 3 + 1
        model.set_normalisation(x[:, :-1].reshape(-1, model.n_x), x[:, 1:].reshape(-1, model.n_x))
        a = torch.rand(4, 12, 4) * 2 - 1
        with torch.inference_mode():
            seq, (h_seq, c_seq) = model(x, a)
            hc, steps = model.initial_state(4), []
            for t in range(12):
                p, hc = model.step(x[:, t], a[:, t], hc)
                steps.append(p)
        assert torch.allclose(torch.stack(steps, 1), seq, atol=1e-5)
        assert torch.allclose(hc[0], h_seq, atol=1e-6) and torch.allclose(hc[1], c_seq, atol=1e-6)


def test_sequence_form_continues_from_a_given_state():
    torch.manual_seed(1)
    model = models()[0]
    x, a = torch.randn(2, 10, 14), torch.randn(2, 10, 4)
    with torch.inference_mode():
        full, _ = model(x, a)
        first, hc = model(x[:, :6], a[:, :6])
        rest, _ = model(x[:, 6:], a[:, 6:], hc)
    assert torch.allclose(torch.cat([first, rest], 1), full, atol=1e-6)


def linear_system(n_seq: int, steps: int, seed: int = 0):
    """x_{t+1} = 0.9 x_t + B a_t: learnable, and far from "next = current"."""
    g = torch.Generator().manual_seed(seed)
    b = torch.randn(4, 14, generator=g) * 0.5
    a = torch.rand(n_seq, steps, 4, generator=g) * 2 - 1
    xs = [torch.randn(n_seq, 14, generator=g)]
    for t in range(steps):
        xs.append(0.9 * xs[-1] + a[:, t] @ b)
    x = torch.stack(xs, 1)
    return x[:, :-1], a, x[:, 1:]


def test_state_model_learns_and_beats_next_equals_current():
    torch.manual_seed(0)
    model = models()[0]
    x, a, y = linear_system(32, 16)
    model.set_normalisation(x.reshape(-1, 14), y.reshape(-1, 14))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        pred, _ = model(x, a)
        loss = squared_error(pred, y)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    assert loss.item() < 0.3 * squared_error(x, y).item()


def test_masked_loss_ignores_padding():
    pred, target = torch.zeros(1, 3, 2), torch.tensor([[[1.0, 1.0], [2.0, 0.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, True, False]])
    assert squared_error(pred, target, mask).item() == pytest.approx((2 + 4) / 2)


def fake_dataset(lengths: list[int]) -> EpisodeDataset:
    """Rows numbered so windows can be checked by value: state row r is [r, r, ...]."""
    n_obs, n_act = sum(t + 1 for t in lengths), sum(lengths)
    return EpisodeDataset(
        root=Path("."), images=np.zeros((n_obs, 1, 1), np.uint8),
        states=np.repeat(np.arange(n_obs, dtype=np.float32)[:, None], 14, 1),
        hull_x=np.zeros(n_obs, np.float32),
        actions=np.repeat(np.arange(n_act, dtype=np.float32)[:, None], 4, 1),
        rewards=np.zeros(n_act, np.float32), episode_lengths=np.array(lengths, np.int64),
        episode_ids=np.arange(len(lengths)), episode_seeds=np.arange(len(lengths)),
        episode_policies=np.array(["ou"] * len(lengths)),
        manifest={},
    )


@pytest.mark.parametrize("phase", [1, 3, 4])
def test_windows_cover_every_transition_once_with_targets_one_step_ahead(phase):
    ds = fake_dataset([5, 9, 2])
    w = make_windows(ds.states, ds, np.arange(3), window=4, phase=phase)
    m = w.mask
    assert w.x.shape[1:] == (4, 14) and w.a.shape[1:] == (4, 4)
    assert int(m.sum()) == 5 + 9 + 2
    x, a, y = w.x[m][:, 0], w.a[m][:, 0], w.target[m][:, 0]
    assert torch.equal(y, x + 1)  # s_{t+1} is the next observation row
    # Observation row o + t pairs with action row o + t - e (episode e has one extra observation).
    obs_rows = sorted(x.tolist())
    expected = [r for o, t in ((0, 5), (6, 9), (16, 2)) for r in range(o, o + t)]
    assert obs_rows == expected
    episode = torch.bucketize(x.contiguous(), torch.tensor([5.5, 15.5]))
    assert torch.equal(a, x - episode)


def test_hidden_states_seen_in_groups_match_one_whole_batch_and_the_step_by_step_cell():
    """Grouping the episodes (each group padded to its own longest) changes neither the rows nor
    their order; every row is the hidden state the policy sees: h_0 = 0, h_{t+1} = advance."""
    lengths = [3, 40, 2, 0, 7, 25, 1]
    ds = fake_dataset(lengths)
    states = ds.states / 100.0
    model = models()[0]
    eps = np.arange(len(lengths))
    assert [g.stop - g.start for g in _consecutive_groups(ds.episode_lengths, 64)] == [1, 1, 3, 2]
    x_all, h_all = hidden_states_seen(model, states, ds, eps, padded_steps=1 << 20)
    x_grp, h_grp = hidden_states_seen(model, states, ds, eps, padded_steps=64)
    assert x_all.shape == (sum(lengths), 14) and torch.equal(x_all, x_grp)
    assert torch.allclose(h_all, h_grp, atol=1e-6)
    obs, act = ds.offsets()
    e = 5  # step through one episode with the cell the rollout engine uses
    rows = slice(int(sum(lengths[:e])), int(sum(lengths[: e + 1])))
    hc = (torch.zeros(1, 28), torch.zeros(1, 28))
    with torch.inference_mode():
        for t in range(lengths[e]):
            assert torch.allclose(h_grp[rows][t], hc[0][0], atol=1e-6)
            x = torch.from_numpy(states[obs[e] + t][None])
            a = torch.from_numpy(ds.actions[act[e] + t][None])
            hc = model.advance(x, a, hc)


def written_out_cell(model, x, a, hc):
    """The LSTM cell's equations on the model's own weights, one op at a time."""
    h, c = hc
    lstm = model.lstm
    gates = F.linear(model._inputs(x, a), lstm.weight_ih_l0, lstm.bias_ih_l0) + \
        F.linear(h, lstm.weight_hh_l0, lstm.bias_hh_l0)
    i, f, g, o = gates.chunk(4, dim=1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c


def test_advance_is_the_written_out_cell_bit_for_bit():
    """``advance`` runs ATen's fused cell; the rollouts' bits must be those of the equations."""
    torch.manual_seed(3)
    for model in models():
        for batch in (1, 8, 32):
            x = torch.randn(batch, model.n_x)
            a = torch.rand(batch, model.n_action) * 2 - 1
            hc = (torch.randn(batch, model.hidden).tanh(), torch.randn(batch, model.hidden))
            with torch.inference_mode():
                got, want = model.advance(x, a, hc), written_out_cell(model, x, a, hc)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def test_the_bound_rollout_cell_follows_in_place_changes_to_the_weights():
    """A rollout engine binds ``rollout_advance`` once; a model changed in place (a
    ``load_state_dict``, an optimiser step) must not leave it on the old weights."""
    torch.manual_seed(4)
    model = StateModel(14, 4, DualModelConfig(state_hidden=28, obs_hidden=32))
    advance = model.rollout_advance()
    x, a = torch.randn(8, 14), torch.rand(8, 4) * 2 - 1
    hc = model.initial_state(8)
    with torch.no_grad():
        model.lstm.weight_ih_l0.mul_(0.5)
        model.x_scale.fill_(2.0)
    with torch.inference_mode():
        got, want = advance(x, a, hc), written_out_cell(model, x, a, hc)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
