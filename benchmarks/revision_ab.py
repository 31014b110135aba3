"""The closed loop of two revisions of this repository, in alternating processes.

    python benchmarks/revision_ab.py --base REV [--rounds 4] [--steps 3000]
                                     [--presets fast paper] [--slots 1 8 32]
                                     [--candidates random|long]

A change that keeps every bit (a copy saved, a look-up hoisted) cannot be switched off inside
one process, so this runs the working tree and ``REV`` (checked out into a temporary git
worktree and imported from there) one after the other, alternating which goes first in each
round, and prints each revision's median env-steps/s and the ratio working tree / ``REV`` of each
round's pair with their median (above 1: the working tree is faster). Each process measures
every preset and slot count on untrained bundles (the presets' own encoder runtime), with
random candidates or long episodes (``--candidates``) as in ``rollout_throughput.closed_loop``,
and the physics-only ceiling around each measurement, printed as the ratio that the README's
tables use. On a shared machine the paired ratios are what count.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "coordinator", "experiments", "pretrain", "worker")

CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1] + "/benchmarks")
import rollout_throughput as rt
from dualm.common.bundle import build_untrained_bundle
from dualm.common.config import load_preset
out = {}
for name in sys.argv[3].split(","):
    bundle = build_untrained_bundle(load_preset(name), seed=0)
    for slots in map(int, sys.argv[4].split(",")):
        before = rt.ceiling(int(sys.argv[2]))
        rate, _ = rt.closed_loop(bundle, slots, int(sys.argv[2]), long=sys.argv[5] == "long")
        after = rt.ceiling(int(sys.argv[2]))
        out[f"{name} B={slots}"] = [rate, (before + after) / 2]
print(json.dumps(out))
"""


def checkout(rev: str, into: Path) -> Path:
    """``rev`` as a worktree under ``into``, and a folder that makes ``import dualm`` find it
    (put first on PYTHONPATH: it shadows the editable install's mapping to the working tree)."""
    tree = into / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(tree), rev],
                   check=True)
    shim = into / "shim" / "dualm"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("")
    for package in PACKAGES:
        (shim / package).symlink_to(tree / package)
    return tree


def measure(tree: Path, shim: Path | None, args: argparse.Namespace) -> dict[str, list[float]]:
    env = dict(os.environ)
    if shim is not None:
        env["PYTHONPATH"] = f"{shim}{os.pathsep}{env.get('PYTHONPATH', '')}"
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), str(args.steps),
                          ",".join(args.presets), ",".join(map(str, args.slots)), args.candidates],
                         cwd=tree, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the revision to compare the working tree with")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3000, help="env steps per measurement")
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"])
    parser.add_argument("--slots", nargs="+", type=int, default=[1, 8, 32])
    parser.add_argument("--candidates", choices=("random", "long"), default="random",
                        help="random candidates, or near a standing policy (long episodes)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="revision_ab_") as tmp:
        base_tree = checkout(args.base, Path(tmp))
        try:
            runs: dict[str, list[dict[str, list[float]]]] = {"base": [], "tree": []}
            for k in range(args.rounds):
                for who in (("base", "tree") if k % 2 == 0 else ("tree", "base")):
                    got = measure(base_tree, Path(tmp) / "shim", args) if who == "base" \
                        else measure(REPO, None, args)
                    runs[who].append(got)
                    print(f"round {k + 1} {who}: " + "  ".join(
                        f"{key} {rate:.0f} ({rate / top:.2f}x)" for key, (rate, top) in got.items()),
                        flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                            str(base_tree)], check=False)
    print(f"\nworking tree against {args.base}, {args.rounds} rounds (steps/s; ratio to the ceiling):")
    for key in runs["tree"][0]:
        pairs = [t[key][0] / b[key][0] for t, b in zip(runs["tree"], runs["base"])]
        med = {w: statistics.median(r[key][0] for r in runs[w]) for w in runs}
        ceil = {w: statistics.median(r[key][0] / r[key][1] for r in runs[w]) for w in runs}
        print(f"  {key:14s} base {med['base']:6.0f} ({ceil['base']:.2f}x)   tree {med['tree']:6.0f} "
              f"({ceil['tree']:.2f}x)   paired tree / base {statistics.median(pairs):.3f} "
              f"(range {min(pairs):.3f}-{max(pairs):.3f})")


if __name__ == "__main__":
    main()
