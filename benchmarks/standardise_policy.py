"""Rewrite a policy evolved on raw inputs for standardised ones (``--standardise-inputs on``).

    python benchmarks/standardise_policy.py RAW.npy --bundle B --policy-hidden 0 --out STD.npy

The first layer absorbs the bundle's input mean and std (``standardised_first_layer``), so the
new vector drives the same walker where no standardised input leaves [-5, 5], and evolution can
carry it on in the standardised metric (``--x0 STD.npy --standardise-inputs on``). Float32
rounding differs, so episodes part after a while (the walker is chaotic): score both with
`dualm evaluate` to see that they are the same walker.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dualm.common.bundle import load_bundle
from dualm.common.config import PolicyConfig
from dualm.common.policy import flatten, policy_shape, unflatten
from dualm.common.policy_inputs import standardised_first_layer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", type=Path)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", choices=("dualm", "so"), default="dualm")
    ap.add_argument("--policy-hidden", type=int, default=32)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    if not bundle.policy_inputs.measured:
        raise SystemExit(f"{a.bundle}: the bundle has no measured input statistics")
    shape = policy_shape(PolicyConfig(kind=a.policy, hidden=a.policy_hidden), bundle.preset)
    w = unflatten(np.load(a.params), shape)
    w1, b1 = standardised_first_layer(torch.from_numpy(w.w1), torch.from_numpy(w.b1),
                                      bundle.policy_inputs)
    np.save(a.out, flatten(w._replace(w1=w1.numpy(), b1=b1.numpy())))
    print(f"{a.out}: {shape.n_params} parameters, first layer rewritten for standardised inputs")


if __name__ == "__main__":
    main()
