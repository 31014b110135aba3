"""Grow a hidden layer on a linear policy without changing what it does (``--policy-skip on``).

    python benchmarks/widen_policy.py LINEAR.npy --bundle B --policy-hidden 8 --out SKIP.npy

The output is a ``skip`` policy, a = tanh(W2 tanh(W1 x + b1) + b2 + Ws x), whose linear path is
the given policy and whose W2 is zero (``widened_linear``): the same walker, which evolution can
carry on with a hidden layer (``--x0 SKIP.npy --policy-hidden 8 --policy-skip on``). For
standardised inputs, rewrite the linear policy first (``standardise_policy.py``), then widen it:
the skip path and W1 see the same inputs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.config import ConfigError, PolicyConfig
from dualm.common.policy import policy_shape, widened_linear


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path, help="a linear policy (--policy-hidden 0)")
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", choices=("dualm", "so"), default="dualm")
    ap.add_argument("--policy-hidden", type=int, required=True, help="width of the new hidden layer")
    ap.add_argument("--lidar", action="store_true", help="the policy sees the lidar (--lidar on)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the hidden layer's W1")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    try:
        policy = PolicyConfig(kind=a.policy, hidden=a.policy_hidden, lidar=a.lidar, skip=True)
        shape = policy_shape(policy, bundle.preset)
        out = widened_linear(np.load(a.params), shape, a.seed)
    except (ConfigError, ValueError) as e:
        raise SystemExit(f"{a.params}: {e}") from None
    np.save(a.out, out)
    print(f"{a.out}: {shape.n_params} parameters ({a.policy_hidden} hidden units, W2 = 0)")


if __name__ == "__main__":
    main()
