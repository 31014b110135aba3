"""`python benchmarks/encoder_inplace_ab.py`: a quiet-machine A/B: the encoder's feature path before (out-of-place scale and ReLU) and after
(in place), interleaved in one process, against the physics-only ceiling of the same run."""
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, "benchmarks")
import rollout_throughput as rt

from dualm.common.bundle import load_bundle
from dualm.common.vae import VAE

torch.set_num_threads(1)
new = VAE._features
def old(self, images_uint8):
    x = images_uint8.unsqueeze(1).to(self.enc_head.weight.dtype) * (1.0 / 255.0)
    if self._nhwc:
        x = x.contiguous(memory_format=torch.channels_last)
    for conv in self.enc:
        x = F.relu(conv(x))
    return x.flatten(1)
ceil = [rt.ceiling(6000) for _ in range(2)]
print("ceiling", [round(c) for c in ceil])
c = sum(ceil) / 2
for preset, slots, steps in (("fast", 1, 3000), ("fast", 8, 8000), ("fast", 32, 12000), ("paper", 8, 4000)):
    # the same files as runs/pretrain-fast and runs/pretrain-paper of the measurement
    b = load_bundle({"fast": "results/make-run/bundle.pt", "paper": "results/paper/bundle.pt"}[preset])
    res = {"old": [], "new": []}
    for rep in range(2):
        for k, f in ((("old", old), ("new", new)) if rep == 0 else (("new", new), ("old", old))):
            VAE._features = f
            res[k].append(rt.closed_loop(b, slots, steps)[0])
    o, n = sum(res["old"]) / 2, sum(res["new"]) / 2
    print(f"{preset} B={slots}: old {[round(v) for v in res['old']]} ({o / c:.3f}x ceiling), "
          f"new {[round(v) for v in res['new']]} ({n / c:.3f}x), new/old {n / o:.3f}", flush=True)
