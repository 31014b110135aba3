"""The ``--device`` rule of the training commands: ``auto`` is CUDA when present, else the CPU.

Rollouts (workers, evaluation) always run on the CPU: one small batch per env step, where a GPU
round trip would cost more than the networks.
"""

from __future__ import annotations

import torch

from dualm.common.errors import InvalidInput

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str) -> str:
    if device not in DEVICES:
        raise InvalidInput(f"--device must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise InvalidInput("--device cuda: this torch build sees no CUDA device")
    return device


def add_device_argument(parser) -> None:
    parser.add_argument("--device", default="auto", choices=DEVICES,
                        help="torch device to train on: auto (CUDA when present, else CPU), cpu, cuda")
