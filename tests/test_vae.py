"""The VAE of eq. (1): shapes for both presets and odd sizes, mu path, and that it learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dualm.common import vae as vae_module
from dualm.common.config import VAEConfig, load_preset
from dualm.common.vae import VAE


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.mark.parametrize("name", ["fast", "paper"])
def test_shapes_of_both_presets(name):
    preset = load_preset(name)
    h, w = preset.env.image_shape
    vae = VAE(preset.env.image_shape, preset.vae)
    x = torch.randint(0, 256, (2, h, w), dtype=torch.uint8)
    recon, mu, logvar = vae(x)
    assert recon.shape == (2, h, w) and mu.shape == logvar.shape == (2, preset.vae.n_z)
    assert vae.encode_mean(x).shape == (2, preset.vae.n_z)
    out = vae.decode(torch.randn(3, preset.vae.n_z))
    assert out.shape == (3, h, w) and out.min() >= 0 and out.max() <= 1


@pytest.mark.parametrize("shape", [(37, 91), (250, 601), (64, 161)])
def test_decoder_retraces_odd_sizes_exactly(shape):
    for encoder in (VAEConfig().encoder, ((8, 8, 4), (16, 4, 2), (32, 4, 2))):
        vae = VAE(shape, VAEConfig(encoder=encoder))
        assert vae.decode(torch.zeros(1, vae.n_z)).shape == (1, *shape)


def test_too_small_an_image_is_a_clear_error():
    with pytest.raises(ValueError, match="shrink"):
        VAE((6, 6), VAEConfig(encoder=((8, 4, 4), (8, 4, 4))))


def test_encode_mean_is_mu_and_takes_raw_uint8():
    torch.manual_seed(0)
    vae = VAE((64, 160), VAEConfig()).eval()
    x = torch.randint(0, 256, (4, 64, 160), dtype=torch.uint8)
    with torch.inference_mode():
        mu, _ = vae.encode(x)
        assert torch.allclose(vae.encode_mean(x), mu, atol=1e-6)
        recon, mu2, _ = vae(x, sample=False)
        assert torch.allclose(recon, vae.decode(mu), atol=1e-6)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="no oneDNN in this torch")
@pytest.mark.parametrize("name", ["fast", "paper"])
def test_the_rollout_encoder_gives_one_image_the_bits_of_a_block(name):
    """The engine's encoder calls oneDNN at every batch size; ``F.conv2d`` would send one image of
    a small 3x3 layer down another path (other bits on some CPUs); at 8 images, where ``F.conv2d``
    picks oneDNN itself, the two are the same kernel."""
    preset = load_preset(name)
    torch.manual_seed(0)
    vae = VAE(preset.env.image_shape, preset.vae).eval().channels_last()
    x = torch.randint(0, 256, (8, *preset.env.image_shape), dtype=torch.uint8)
    with torch.inference_mode():
        block = vae.conv_features(x)
        for i in range(3):
            assert torch.equal(vae.conv_features(x[i : i + 1]), block[i : i + 1])
        y = x.unsqueeze(1).float().mul_(1 / 255).contiguous(memory_format=torch.channels_last)
        for conv in vae.enc:
            assert torch.equal(vae_module._onednn_conv(conv, y), conv(y))
            y = torch.relu(conv(y))


def synthetic_frames(n: int, shape=(64, 160), seed: int = 0) -> torch.Tensor:
    """Sky over ground at a random height with a white box: the walker's images, simplified."""
    rng = np.random.default_rng(seed)
    h, w = shape
    frames = np.full((n, h, w), 220, np.uint8)
    for f in frames:
        f[rng.integers(h // 3, h - 4):] = 110
        x, y = rng.integers(0, w - 12), rng.integers(0, h - 8)
        f[y : y + 6, x : x + 10] = 255
    return torch.from_numpy(frames)


def test_loss_goes_down_by_a_clear_margin():
    torch.manual_seed(0)
    vae = VAE((64, 160), VAEConfig())
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    x = synthetic_frames(32)
    losses = []
    for _ in range(40):
        loss, rec, kl = vae.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        assert kl.item() >= 0
    assert np.mean(losses[-5:]) < 0.3 * losses[0]


@pytest.mark.parametrize("name", ["fast", "paper"])
def test_the_onnxruntime_encoder_is_the_torch_one_within_rounding_and_batch_invariant(name):
    """``vae.runtime = "onnxruntime"``: the same convolutions (to float rounding), every image
    the same bits alone or in a batch, and run to run -- what the engine's blocks rely on."""
    preset = load_preset(name)
    torch.manual_seed(0)
    vae = VAE(preset.env.image_shape, preset.vae).eval().channels_last()
    x = torch.randint(0, 256, (8, *preset.env.image_shape), dtype=torch.uint8)
    with torch.inference_mode():
        ort = vae.conv_features(x, runtime="onnxruntime")
        ref = vae.conv_features(x, runtime="torch")
        assert ort.shape == ref.shape and ort.dtype == torch.float32
        assert torch.allclose(ort, ref, rtol=0, atol=1e-5)
        assert torch.equal(vae.conv_features(x, runtime="onnxruntime"), ort)
        for live in ([0], [3], [1, 2, 6]):
            assert torch.equal(vae.conv_features(x, live, "onnxruntime")[live], ort[live]), live
        assert torch.allclose(vae.encode_mean(x, runtime="onnxruntime"), vae.encode_mean(x),
                              atol=1e-5)
    assert vae.convs_batch_invariant(preset.env.image_shape, 8, runtime="onnxruntime")


def _cast_then_mul(model_bytes: bytes) -> bytes:
    """The encoder graph with its input stage in its first form: Unsqueeze, Cast, Mul by 1/255."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load_from_string(model_bytes)
    nodes = list(model.graph.node)
    assert [n.op_type for n in nodes[:2]] == ["DequantizeLinear", "Unsqueeze"]
    first = [helper.make_node("Unsqueeze", ["images", "channel_axis"], ["grey_u8"]),
             helper.make_node("Cast", ["grey_u8"], ["grey_f"], to=TensorProto.FLOAT),
             helper.make_node("Mul", ["grey_f", "to_unit"], ["x0"])]
    del model.graph.node[:]
    model.graph.node.extend(first + nodes[2:])
    return model.SerializeToString()


@pytest.mark.parametrize("name", ["fast", "paper"])
def test_the_onnxruntime_input_stage_keeps_the_bits_of_cast_then_mul(name):
    """The graph turns pixels to [0, 1] with one DequantizeLinear; the bits must stay those of
    its first form (Cast, then Mul by float32(1/255)), which earlier ORT runs were made with."""
    import onnxruntime as ort

    from dualm.common.encoder_runtime import encoder_graph, onnx_convs, session_options

    preset = load_preset(name)
    torch.manual_seed(0)
    vae = VAE(preset.env.image_shape, preset.vae).eval()
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, *preset.env.image_shape), dtype=np.uint8)
    images[0].flat[:256] = np.arange(256)  # every pixel value at least once
    first_form = ort.InferenceSession(_cast_then_mul(encoder_graph(vae)), session_options(),
                                      providers=["CPUExecutionProvider"])
    expected = first_form.run(["features"], {"images": images})[0]
    assert np.array_equal(onnx_convs(vae)(images), expected)


@pytest.mark.parametrize("name, chunk", [("fast", 32), ("paper", 4)])
def test_the_onnxruntime_encoder_runs_a_block_in_cache_sized_chunks_with_the_whole_blocks_bits(
        name, chunk):
    """At 250x600 a block is convolved four images at a time (its first maps then stay in the
    L2 cache); that must give every image the bits of the block run whole."""
    import onnxruntime as ort

    from dualm.common.encoder_runtime import cache_chunk, encoder_graph, onnx_convs, session_options

    preset = load_preset(name)
    torch.manual_seed(0)
    vae = VAE(preset.env.image_shape, preset.vae).eval()
    assert cache_chunk(vae) == chunk
    images = np.random.default_rng(1).integers(0, 256, (2 * chunk + 1, *preset.env.image_shape),
                                               dtype=np.uint8)
    whole = ort.InferenceSession(encoder_graph(vae), session_options(),
                                 providers=["CPUExecutionProvider"])
    assert np.array_equal(onnx_convs(vae)(images), whole.run(["features"], {"images": images})[0])


def test_the_onnxruntime_encoder_follows_changed_weights_and_refuses_gradients():
    torch.manual_seed(0)
    vae = VAE((64, 160), VAEConfig()).eval()
    x = torch.randint(0, 256, (2, 64, 160), dtype=torch.uint8)
    with torch.inference_mode():
        before = vae.conv_features(x, runtime="onnxruntime")
    with torch.no_grad():
        vae.enc[0].bias.add_(0.5)  # as an optimiser step would: the session is rebuilt
    with torch.inference_mode():
        after = vae.conv_features(x, runtime="onnxruntime")
        assert not torch.equal(after, before)
        assert torch.allclose(after, vae.conv_features(x, runtime="torch"), atol=1e-5)
    with torch.no_grad():
        vae.enc[1].weight.data.mul_(2)  # through .data: no version bump, still seen
    with torch.inference_mode():
        assert torch.allclose(vae.conv_features(x, runtime="onnxruntime"),
                              vae.conv_features(x, runtime="torch"), atol=1e-5)
        vae.enc[1].weight.data.mul_(0.5)
        with pytest.raises(ValueError, match="uint8"):
            vae.conv_features(x.float(), runtime="onnxruntime")
    with pytest.raises(ValueError, match="no gradients"):
        vae.conv_features(x, runtime="onnxruntime")
    import copy
    import pickle

    twin = copy.deepcopy(vae)  # the session stays behind; the copy builds its own
    with torch.inference_mode():
        assert torch.equal(twin.conv_features(x, runtime="onnxruntime"), after)
        assert torch.equal(pickle.loads(pickle.dumps(vae)).conv_features(x, runtime="onnxruntime"),
                           after)
    with pytest.raises(ValueError, match="runtime"):
        vae.conv_features(x, runtime="tvm")


def test_a_wrong_encoder_runtime_is_a_config_error():
    from dualm.common.config import ConfigError

    with pytest.raises(ConfigError, match="vae.runtime"):
        VAEConfig(runtime="onnx")
    assert load_preset("fast").vae.runtime == load_preset("paper").vae.runtime == "onnxruntime"
