"""Grow a hidden layer (``--policy-skip on``) or a gate to the hand-written gait (``--base-gait
gated``) on an evolved linear policy, without changing what it does (or next to nothing).

    python benchmarks/widen_policy.py LINEAR.npy --bundle B --policy-hidden 8 --out SKIP.npy
    python benchmarks/widen_policy.py LINEAR.npy --bundle B --policy-hidden 0 --gate-bias -4 \\
        --out GATED.npy

With ``--policy-hidden N`` > 0 the output is a ``skip`` policy, a = tanh(W2 tanh(W1 x + b1) + b2 +
Ws x), whose linear path is the given policy and whose W2 is zero (``widened_linear``): the same
walker, which evolution can carry on with a hidden layer (``--x0 SKIP.npy --policy-hidden 8
--policy-skip on``). With ``--gate-bias B`` it also gets a gate, g = sigmoid(Wg x + bg) with Wg =
0 and bg = B (``with_gate``): the walker blends sigmoid(B) of gymnasium's gait into its actions
(0.018 at -4), and evolution can open the gate where the gait does better (``--x0 GATED.npy
--base-gait gated``). For standardised inputs, rewrite the linear policy first
(``standardise_policy.py``), then widen it: the skip path and W1 see the same inputs.

``--add-lidar`` gives a policy evolved blind gymnasium's 10 lidar values as inputs with zero weights
(``with_lidar``), the same walker, to carry on with ``--lidar on``:

    python benchmarks/widen_policy.py LINEAR.npy --bundle B --policy-hidden 0 --add-lidar \
        --out LIDAR.npy

``--add-clock T`` gives the linear policy the clock of period T (``with_clock``: sin and cos of
the episode's phase, zero weights), the same walker, to carry on with ``--clock-period T``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, PolicyConfig
from dualm.common.policy import policy_shape, widened_linear, with_clock, with_gate, with_lidar


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path, help="a linear policy (--policy-hidden 0)")
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", choices=("dualm", "so"), default="dualm")
    ap.add_argument("--policy-hidden", type=int, required=True,
                    help="width of the new hidden layer (0: none, with --gate-bias)")
    ap.add_argument("--gate-bias", type=float, default=None,
                    help="add a gate to the base gait with this bias (--base-gait gated)")
    ap.add_argument("--lidar", action="store_true", help="the policy sees the lidar (--lidar on)")
    ap.add_argument("--add-lidar", action="store_true",
                    help="give the blind policy the lidar, with zero weights (the output has --lidar on)")
    ap.add_argument("--clock-period", type=int, default=0,
                    help="the policy has a clock of this period (--clock-period T)")
    ap.add_argument("--add-clock", type=int, default=0, metavar="T",
                    help="give the policy a clock of period T, with zero weights (the output has "
                         "--clock-period T)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the hidden layer's W1")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    try:
        if a.policy_hidden == 0 and a.gate_bias is None and not a.add_lidar and not a.add_clock:
            raise ValueError("nothing to grow: give --policy-hidden N > 0, --gate-bias B, "
                             "--add-lidar, --add-clock T or several")
        if a.add_lidar and a.lidar:
            raise ValueError("--add-lidar is for a policy without the lidar; --lidar says it has it")
        if a.add_clock < 0 or a.add_clock == 1:
            raise ValueError(f"--add-clock must be a period of 2 steps or more, got {a.add_clock}")
        if a.add_clock and a.clock_period:
            raise ValueError("--add-clock is for a policy without a clock; --clock-period says it "
                             "has one")
        gait = "gated" if a.gate_bias is not None else "none"
        period = a.clock_period or a.add_clock
        policy = PolicyConfig(kind=a.policy, hidden=a.policy_hidden, lidar=a.lidar or a.add_lidar,
                              skip=a.policy_hidden > 0, base_gait=gait, clock_period=period)
        shape = policy_shape(policy, bundle.preset)
        out = np.load(a.params)
        # first the inputs' new columns on the linear policy, then what grows
        if a.add_lidar:
            linear = policy_shape(PolicyConfig(kind=a.policy, hidden=0, lidar=True,
                                               clock_period=a.clock_period), bundle.preset)
            out = with_lidar(out, linear)
        if a.add_clock:
            linear = policy_shape(PolicyConfig(kind=a.policy, hidden=0, lidar=policy.lidar,
                                               clock_period=a.add_clock), bundle.preset)
            out = with_clock(out, linear)
        if a.policy_hidden:
            out = widened_linear(out, dataclasses.replace(shape, gate=False), a.seed)
        if a.gate_bias is not None:
            out = with_gate(out, shape, a.gate_bias)
    except (ConfigError, ValueError) as e:
        raise SystemExit(f"{a.params}: {e}") from None
    np.save(a.out, out)
    print(f"{a.out}: {shape.n_params} parameters ({a.policy_hidden} hidden units"
          f"{', W2 = 0' if a.policy_hidden else ''}{', lidar weights 0' if a.add_lidar else ''}"
          f"{f', clock of {a.add_clock} steps, weights 0' if a.add_clock else ''}"
          f"{f', gate bias {a.gate_bias:g}' if a.gate_bias is not None else ''})")


if __name__ == "__main__":
    main()
