"""A warm start for evolution: the DualM policy fitted to gymnasium's heuristic gait.

    python benchmarks/heuristic_x0.py --bundle results/fast/bundle.pt --out X0.npy \\
        [--episodes 48 --noise 0.3 --epochs 400 --seed 0]
    python benchmarks/learning_study.py --bundle results/fast/bundle.pt --x0 X0.npy --sigma0 0.1 ...

Behaviour cloning (a deviation from the paper, whose policy starts from nothing): the walker runs
gymnasium's hand-written state-machine gait (``BipedalWalkerHeuristics``, blind, as in
``heuristic_yardstick.py``) on training terrains, with Gaussian noise on the executed actions so
the data also covers the states just off its path; every step records the policy's input
(s, z, h_sm, h_om, computed as the rollout engine computes them: the dual models advance on the
executed action) and the gait's action. The 90 -> 32 -> 4 tanh network is then fitted to those
actions (mean squared error, Adam, full batch) and written in the flat layout CMA-ES evolves.
After the first fit, ``--dagger`` rounds let the fitted policy drive while the gait's state
machine, fed the same observations, labels every step (DAgger), and refit on all the data. Each
fit is scored on validation terrains (full episodes, the study's rules).

Measured 2026-12-17 (``results/study/imitation/dagger.jsonl``): it does not give a walking start.
The network fits the gait's own episodes (MSE 0.004) but walks 3 units and falls in every
validation episode (-8.6); four DAgger rounds (81k steps) raise the MSE to 0.034 and end at -10.
A feedforward policy on these inputs cannot tell the state machine's phases apart, so the
evolution study did not use it as a warm start.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics
from learning_study import held_out  # the sibling script (benchmarks/ is on sys.path)

from dualm.common.bundle import load_bundle
from dualm.common.env import make_env
from dualm.common.policy import PolicyWeights, flatten, policy_shape
from dualm.common.seeds import episode_seeds
from dualm.worker.engine import RolloutEngine

DEMO_RUN_SEED = 0x44454D4F
"""Run seed of the demonstration terrains: training-stream seeds (bit 30 clear), never the
validation or test terrains."""


def demonstrations(bundle, episodes: int, noise: float, seed: int, round_: int = 0,
                   learner: torch.nn.Module | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(inputs [N, 90], gait actions [N, 4]) along noisy episodes of the gait, or with a
    ``learner``, along the learner's own episodes with the gait's actions as labels (DAgger: the
    state machine follows the learner's observations)."""
    env = make_env(bundle.preset.env)
    rng = np.random.default_rng([seed, round_])
    xs, ys = [], []
    convs = bundle.vae.rollout_convs(bundle.preset.vae.runtime)  # bound once, as the engine does
    for i, terrain in enumerate(episode_seeds(DEMO_RUN_SEED, round_, episodes)):
        obs, _ = env.reset(seed=terrain)
        gait = BipedalWalkerHeuristics()
        hidden = [torch.zeros(1, m.lstm.hidden_size) for m in (bundle.state_model, bundle.obs_model)
                  for _ in range(2)]
        done = False
        with torch.inference_mode():
            while not done:
                s = torch.from_numpy(np.asarray(obs["state"], np.float32))[None]
                z = bundle.vae.mean_head(convs(torch.from_numpy(obs["image"])[None]))
                x = torch.cat([s, z, hidden[0], hidden[2]], dim=1)
                xs.append(x[0].numpy())
                target = gait.step_heuristic(np.concatenate([obs["state"], np.zeros(10)]))
                ys.append(np.clip(target, -1.0, 1.0))
                own = target if learner is None else learner(x)[0].numpy()
                act = np.clip(own + noise * rng.standard_normal(4), -1.0, 1.0).astype(np.float32)
                a = torch.from_numpy(act)[None]
                hidden[0], hidden[1] = bundle.state_model.advance(s, a, (hidden[0], hidden[1]))
                hidden[2], hidden[3] = bundle.obs_model.advance(z, a, (hidden[2], hidden[3]))
                obs, _, terminated, truncated, _ = env.step(act)
                done = terminated or truncated
        print(f"\rdemonstrations: episode {i + 1}/{episodes}, {len(xs)} steps", end="", flush=True)
    print()
    return np.asarray(xs, np.float32), np.asarray(ys, np.float32)


def fit(x: np.ndarray, y: np.ndarray, hidden: int, epochs: int, seed: int
        ) -> tuple[torch.nn.Sequential, float]:
    """The two tanh layers fitted to ``y`` (MSE, Adam); returns the network and the final loss."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.Tanh(),
                              torch.nn.Linear(hidden, y.shape[1]), torch.nn.Tanh())
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    for epoch in range(epochs):
        loss = torch.nn.functional.mse_loss(net(xt), yt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if epoch % 50 == 0 or epoch == epochs - 1:
            print(f"\rfit: epoch {epoch + 1}/{epochs}, mse {loss.item():.4f}", end="", flush=True)
    print()
    return net, float(loss.item())


def flat_params(net: torch.nn.Sequential) -> np.ndarray:
    l1, l2 = net[0], net[2]
    return flatten(PolicyWeights(*(t.detach().numpy() for t in (l1.weight, l1.bias, l2.weight,
                                                                   l2.bias))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--out", required=True, help="the fitted policy (.npy, the flat layout)")
    ap.add_argument("--episodes", type=int, default=48, help="demonstration episodes")
    ap.add_argument("--noise", type=float, default=0.3, help="std of the executed actions' noise")
    ap.add_argument("--epochs", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dagger", type=int, default=3,
                    help="DAgger rounds after the first fit (the learner drives, the gait labels)")
    ap.add_argument("--eval-episodes", type=int, default=32)
    a = ap.parse_args()
    torch.set_num_threads(1)
    bundle = load_bundle(a.bundle)
    policy = bundle.preset.policy
    if policy.kind != "dualm" or policy.standardise_inputs:
        raise SystemExit("heuristic_x0: fits the dualm policy on raw inputs only")
    shape = policy_shape(policy, bundle.preset)
    scorer = RolloutEngine(bundle, policy, slots=16)
    x, y = demonstrations(bundle, a.episodes, a.noise, a.seed)
    for round_ in range(a.dagger + 1):
        net, mse = fit(x, y, shape.hidden, a.epochs, a.seed)
        params = flat_params(net)
        assert params.shape == (shape.n_params,)
        score = held_out(scorer, params, a.eval_episodes, "validation")
        print(json.dumps({"round": round_, "demo_steps": len(x), "mse": round(mse, 4),
                          "validation": score}), flush=True)
        if round_ < a.dagger:
            with torch.inference_mode():
                more = demonstrations(bundle, a.episodes, a.noise, a.seed, round_ + 1, net)
            x, y = np.concatenate([x, more[0]]), np.concatenate([y, more[1]])
    np.save(a.out, params.astype(np.float64))


if __name__ == "__main__":
    main()
