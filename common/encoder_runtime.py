"""The encoder's convolutions as an ONNX Runtime session, for rollouts (``vae.runtime``).

The rollout engine runs the encoder once per env step and slot. Its stages have 1-32 channels,
where oneDNN's per-call set-up outweighs the arithmetic at 64x160 (README, "Rollout engine");
ONNX Runtime's MLAS kernels run the same graph 2-4x faster there. The graph is the encoder's
convolution stack as ``VAE.conv_features`` computes it -- uint8 [N, H, W] -> float / 255, each
stage's Conv + ReLU, flattened in NCHW order -- built from the VAE's own weights, so the head,
the policy and the LSTMs downstream are unchanged.

Determinism: one intra-op thread, sequential execution. MLAS computes every image of a batch by
the same kernel, so an image gets the same bits at every batch size (checked at engine start,
``VAE.convs_batch_invariant``, as for torch) and run to run; the bits differ from torch's by
about 1e-7 (other kernels), which is why the runtime is a constant of a bundle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the VAE imports this module lazily; no cycle at run time
    from dualm.common.vae import VAE

OPSET = 17
"""The ONNX operator set of the graph (DequantizeLinear, Unsqueeze, Conv, Relu, Flatten: all stable)."""


def runtime_version() -> str:
    """ONNX Runtime's version (its kernels set the bits, as torch's do): part of the CPU class."""
    import onnxruntime

    return str(onnxruntime.__version__)


def encoder_graph(vae: VAE) -> bytes:
    """The serialised ONNX model of ``vae``'s convolutions: images [N, H, W] uint8 -> features
    [N, C*h*w] float32 (what ``VAE.conv_features`` returns)."""
    from onnx import TensorProto, helper, numpy_helper

    h, w = vae.image_shape
    weights = [numpy_helper.from_array(np.array([1], np.int64), "channel_axis"),
               numpy_helper.from_array(np.array(1.0 / 255.0, np.float32), "to_unit"),
               numpy_helper.from_array(np.array(0, np.uint8), "black")]
    # float(x - 0) * float32(1/255) in one pass over the images: the bits of a Cast then a Mul
    # (the graph's first form), with 5-12% less encoder time at 250x600.
    nodes = [helper.make_node("DequantizeLinear", ["images", "to_unit", "black"], ["grey"]),
             helper.make_node("Unsqueeze", ["grey", "channel_axis"], ["x0"])]
    x = "x0"
    for i, conv in enumerate(vae.enc):
        c = conv  # nn.Conv2d: square kernels, strides and paddings (``vae._padding``)
        weight = c.weight.detach().contiguous()  # OIHW, whatever layout the engine gave it
        weights += [numpy_helper.from_array(weight.numpy().astype(np.float32), f"w{i}"),
                    numpy_helper.from_array(c.bias.detach().numpy().astype(np.float32), f"b{i}")]
        k, s, p = c.kernel_size[0], c.stride[0], c.padding[0]
        nodes += [helper.make_node("Conv", [x, f"w{i}", f"b{i}"], [f"conv{i}"],
                                   kernel_shape=[k, k], strides=[s, s], pads=[p, p, p, p]),
                  helper.make_node("Relu", [f"conv{i}"], [f"relu{i}"])]
        x = f"relu{i}"
    nodes.append(helper.make_node("Flatten", [x], ["features"], axis=1))
    graph = helper.make_graph(
        nodes, "dualm_encoder_convs",
        [helper.make_tensor_value_info("images", TensorProto.UINT8, ["n", h, w])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", None])], weights)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8  # readable by every ONNX Runtime the package accepts
    return bytes(model.SerializeToString())


def onnx_convs(vae: VAE) -> Callable[[np.ndarray], np.ndarray]:
    """A function images [N, H, W] uint8 (C-contiguous) -> features [N, C*h*w] float32 running
    ``vae``'s convolutions on ONNX Runtime, one thread."""
    import onnxruntime as ort

    session = ort.InferenceSession(encoder_graph(vae), session_options(),
                                   providers=["CPUExecutionProvider"])
    outputs = ["features"]
    chunk = cache_chunk(vae)

    def run(images: np.ndarray) -> np.ndarray:
        return session.run(outputs, {"images": images})[0]

    def convs(images: np.ndarray) -> np.ndarray:
        if len(images) <= chunk:
            return run(images)
        # Every image gets the same bits at every batch size, so the chunks change no bit
        # (tests/test_vae.py); they change where each stage's maps live between stages.
        return np.concatenate([run(images[i:i + chunk]) for i in range(0, len(images), chunk)])

    return convs


CHUNK_BYTES = 3 << 19
"""How much of one stage's output a chunk of images may make (1.5 MB), chosen by measurement: at
250x600, chunks of 1, 2 and 4 images all beat whole blocks of 8, and 4 by the most (1.2 MB of
first maps, about one core's L2 cache on the CPUs measured)."""


def cache_chunk(vae: VAE) -> int:
    """How many images the session convolves at a time: the largest power of two whose largest
    stage output fits in ``CHUNK_BYTES``. MLAS runs each stage over the whole batch before the
    next, so at 250x600 a block of 8 sends its 8x63x150 first maps (300 kB an image) out to the
    L3 and back; in chunks of 4 they stay near the core, and the `paper` closed loop runs
    1.1-1.3x faster (``benchmarks/encoder_chunk_ab.py``). At 64x160 (41 kB an image) the chunk is
    32: a `fast` engine's blocks (8, or 32 at once) run whole, as before."""
    from dualm.common.vae import stage_sizes

    sizes = stage_sizes(vae.image_shape, [(c.out_channels, c.kernel_size[0], c.stride[0])
                                         for c in vae.enc])
    largest = max(4 * c.out_channels * h * w for c, (h, w) in zip(vae.enc, sizes, strict=True))
    chunk = 1
    while 2 * chunk * largest <= CHUNK_BYTES:
        chunk *= 2
    return chunk


def session_options():
    """One intra-op thread, sequential, spinning off: the options every encoder session runs with."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # a worker is one core; more threads would also vary the bits
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options
