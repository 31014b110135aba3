"""The CPU class a machine's floating-point results belong to.

A rollout's returns are bit-for-bit functions of (bundle, parameters, seed) on one class of
machine: the engine's fixed kernel blocks and a fresh Box2D world per episode see to that. Across
classes they are not. oneDNN (the convolutions), MKL (the linear layers and LSTM cells) and
ATen's vectorised kernels each pick code by the instruction set at run time, so an AVX-512 CPU
and an AVX2 one sum in other orders. An episode is chaotic: a last-bit difference early on
becomes another return by the end (measured: 9.94 on the machine that committed `results/fast`
against 14.23 on an AVX2 AMD EPYC, the same policy and terrain). The statistics agree; the digits
do not.

So the class is recorded wherever digits are compared or promised: in `dualm evaluate`'s
report, and in the committed replay references that `tests/test_results.py` checks.
"""

from __future__ import annotations

import platform
from pathlib import Path

import torch

from dualm.common.config import ENCODER_RUNTIMES
from dualm.common.wire import MAX_CLASS_LEN


def cpu_vendor(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """``GenuineIntel``, ``AuthenticAMD``, ... (MKL takes other code paths per vendor), or what
    ``platform.processor()`` says where there is no /proc/cpuinfo."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def numerics_class(encoder_runtime: str = "torch") -> str:
    """e.g. ``x86_64 AuthenticAMD AVX2 torch-2.13.0+cpu`` (``encoder_runtime`` ``torch``), or
    with `` onnxruntime-1.32.0`` after it where ONNX Runtime runs the encoder
    (``vae.runtime``): its kernels then set the encoder's bits.

    Machines of different classes give different bits for the same rollout. One class is a
    necessary condition for the same bits, not a proof: MKL and oneDNN also branch on the CPU
    generation within an instruction set and obey environment variables (``MKL_CBWR``,
    ``ONEDNN_MAX_CPU_ISA``), which the class does not capture."""
    parts = [platform.machine(), cpu_vendor(), torch.backends.cpu.get_cpu_capability(),
             f"torch-{torch.__version__}"]
    if encoder_runtime not in ENCODER_RUNTIMES:
        raise ValueError(f"encoder runtime must be one of {ENCODER_RUNTIMES}, got {encoder_runtime!r}")
    if encoder_runtime == "onnxruntime":
        from dualm.common.encoder_runtime import runtime_version

        parts.append(f"onnxruntime-{runtime_version()}")
    # one word per part ("NO AVX", Windows' processor strings), bounded for the wire
    return " ".join(p.replace(" ", "_") for p in parts)[:MAX_CLASS_LEN]
