"""Rewrite a policy evolved on raw inputs for standardised ones (``--standardise-inputs on``).

    python benchmarks/standardise_policy.py RAW.npy --bundle B --policy-hidden 0 --out STD.npy

The first layer absorbs the bundle's input mean and std (``standardised_weights``), and so do
the other maps that read the inputs, a skip path's Ws (into b2) and a gate's Wg (into bg), so the
new vector drives the same walker where no standardised input leaves [-5, 5], and evolution can
carry it on in the standardised metric (``--x0 STD.npy --standardise-inputs on``). Float32
rounding differs, so episodes part after a while (the walker is chaotic): score both with
`dualm evaluate` to see that they are the same walker.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dualm.common.bundle import load_bundle
from dualm.common.config import BASE_GAITS, ConfigError, PolicyConfig
from dualm.common.options import on_off
from dualm.common.policy import flatten, policy_shape, standardised_weights, unflatten


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", choices=("dualm", "so"), default="dualm")
    ap.add_argument("--policy-hidden", type=int, default=32)
    ap.add_argument("--policy-skip", type=on_off, default=False, metavar="on|off",
                    help="the policy has a linear path beside its hidden layer")
    ap.add_argument("--base-gait", choices=BASE_GAITS, default="none")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    if not bundle.policy_inputs.measured:
        raise SystemExit(f"{a.bundle}: the bundle has no measured input statistics")
    try:
        policy = PolicyConfig(kind=a.policy, hidden=a.policy_hidden, skip=a.policy_skip,
                              base_gait=a.base_gait)
        shape = policy_shape(policy, bundle.preset)
        w = unflatten(np.load(a.params), shape)
    except (ConfigError, ValueError) as e:
        raise SystemExit(f"{a.params}: {e}") from None
    np.save(a.out, flatten(standardised_weights(w, shape, bundle.policy_inputs)))
    print(f"{a.out}: {shape.n_params} parameters, every map of the inputs rewritten for "
          "standardised ones")


if __name__ == "__main__":
    main()
