"""The model bundle: round trips, hashes, and one-line BundleErrors for every kind of bad file;
plus the CLI chain collect -> train-vae -> train-models -> figures and the pipeline, tiny budgets."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dualm.common import bundle as bundle_module
from dualm.common import env as env_module
from dualm.common.bundle import (
    BundleError,
    build_untrained_bundle,
    bundle_from_bytes,
    bundle_to_bytes,
    content_sha256,
    load_bundle,
)
from dualm.common.config import load_preset
from dualm.common.policy_inputs import MIN_STD


def outputs(b):
    """Every network's output on fixed inputs."""
    g = torch.Generator().manual_seed(0)
    h, w = b.preset.env.image_shape
    images = torch.randint(0, 256, (2, h, w), dtype=torch.uint8, generator=g)
    s, z, a = torch.randn(2, 14, generator=g), torch.randn(2, 16, generator=g), torch.rand(2, 4, generator=g)
    with torch.inference_mode():
        return [
            b.vae.encode_mean(images), b.vae.decode(z),
            *b.state_model.step(s, a, b.state_model.initial_state(2))[0:1],
            b.obs_model(z[:, None].repeat(1, 3, 1), a[:, None].repeat(1, 3, 1))[0],
        ]


def test_round_trip_gives_identical_outputs_and_frozen_networks(tiny_bundle_path):
    original = build_untrained_bundle(load_preset("fast"), seed=0)
    loaded = load_bundle(tiny_bundle_path)
    assert loaded.sha256 == original.sha256
    assert loaded.preset == original.preset
    assert loaded.provenance["stage"] == "untrained" and loaded.provenance["trained"] is False
    for a, b in zip(outputs(original), outputs(loaded)):
        assert torch.equal(a, b)
    for net in (loaded.vae, loaded.state_model, loaded.obs_model):
        assert not net.training and not any(p.requires_grad for p in net.parameters())
    again = bundle_from_bytes(loaded.to_bytes(), expected_sha256=original.sha256)
    assert again.sha256 == original.sha256


def test_hash_depends_on_content_only():
    fast = load_preset("fast")
    a, b = build_untrained_bundle(fast, seed=0), build_untrained_bundle(fast, seed=1)
    assert a.sha256 != b.sha256
    assert a.sha256 == build_untrained_bundle(fast, seed=0).sha256  # same seed, same bundle
    data = bundle_to_bytes(a.preset, a.networks, a.provenance)
    assert bundle_from_bytes(data).sha256 == a.sha256


def test_sizes_match_the_env():
    assert (bundle_module.N_STATE, bundle_module.N_ACTION) == (env_module.N_STATE, env_module.N_ACTION)


def payload_of(path) -> dict:
    return torch.load(path, weights_only=True)


def resave(payload: dict, path, rehash: bool = False) -> None:
    if rehash:
        payload["sha256"] = content_sha256(payload["preset"], payload["provenance"], payload["weights"])
    torch.save(payload, path)


def expect_error(path, *fragments: str) -> str:
    with pytest.raises(BundleError) as info:
        load_bundle(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_truncated_and_garbage_files(tiny_bundle_path, tmp_path):
    data = tiny_bundle_path.read_bytes()
    (tmp_path / "half.pt").write_bytes(data[: len(data) // 2])
    expect_error(tmp_path / "half.pt", "truncated")
    (tmp_path / "empty.pt").write_bytes(b"")
    expect_error(tmp_path / "empty.pt", "empty")
    (tmp_path / "text.pt").write_bytes(b"not a bundle at all")
    expect_error(tmp_path / "text.pt", "not a torch.save archive")
    # A torch.save archive holding an arbitrary object: refused without torch's paragraph.
    import torch

    torch.save({"model": torch.nn.Linear(2, 2)}, tmp_path / "module.pt")
    expect_error(tmp_path / "module.pt", "objects other than plain data")
    expect_error(tmp_path / "missing.pt", "cannot read")


def test_altered_content_is_a_sha_mismatch(tiny_bundle_path, tmp_path):
    payload = payload_of(tiny_bundle_path)
    payload["weights"]["state_model"]["head.bias"] += 1e-3
    resave(payload, tmp_path / "altered.pt")
    expect_error(tmp_path / "altered.pt", "sha256 mismatch")
    payload = payload_of(tiny_bundle_path)
    payload["provenance"]["stage"] = "complete"
    resave(payload, tmp_path / "relabelled.pt")
    expect_error(tmp_path / "relabelled.pt", "sha256 mismatch")


def test_flipped_bytes_never_pass(tiny_bundle_path, tmp_path):
    data = bytearray(tiny_bundle_path.read_bytes())
    for i, at in enumerate((len(data) // 3, len(data) // 2, 2 * len(data) // 3)):
        bad = bytearray(data)
        bad[at] ^= 0xFF
        (tmp_path / f"flip{i}.pt").write_bytes(bytes(bad))
        expect_error(tmp_path / f"flip{i}.pt")


def test_expected_sha_is_checked(tiny_bundle_path):
    with pytest.raises(BundleError, match="not the expected"):
        bundle_from_bytes(tiny_bundle_path.read_bytes(), expected_sha256="0" * 64, source="net")


@pytest.mark.parametrize(
    "change, rehash, fragment",
    [
        (lambda p: p.update(magic="something-else"), False, "not a DualM model bundle"),
        (lambda p: p.update(format_version=99), False, "format version 99"),
        (lambda p: p.pop("provenance"), False, "missing key 'provenance'"),
        (lambda p: p["weights"].pop("obs_model"), False, "weights must hold"),
        # Rehashed: a well-formed file whose content does not fit its own preset.
        (lambda p: p["weights"]["vae"].pop("enc_head.bias"), True, "missing weight 'enc_head.bias'"),
        (lambda p: p["preset"]["models"].update(state_hidden=20), True, "has shape"),
        (lambda p: p["preset"]["env"].update(image_shape=(0, 5)), True, "bad preset"),
    ],
)
def test_mismatched_bundles_raise_one_line_errors(tiny_bundle_path, tmp_path, change, rehash,
                                                   fragment):
    payload = payload_of(tiny_bundle_path)
    change(payload)
    path = tmp_path / "bad.pt"
    resave(payload, path, rehash=rehash)
    expect_error(path, fragment)


def test_bytes_path_names_its_source():
    with pytest.raises(BundleError, match=r"^bundle bundle/abc: "):
        bundle_from_bytes(b"\x00" * 100, source="bundle/abc")
    buf = io.BytesIO()
    torch.save({"magic": "dualm-bundle"}, buf)
    with pytest.raises(BundleError, match="format version"):
        bundle_from_bytes(buf.getvalue())


# ------------------------------------------------------------------------ CLI smoke tests
def dualm(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dualm.common.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=240)


def test_cli_corrupt_bundle_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    r = dualm("figures", "--bundle", str(bad), "--out", str(tmp_path / "f"))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bad.pt" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_cli_chain_collect_train_vae_train_models_figures(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    steps = [
        ("collect", "--out", str(data), "--episodes", "4", "--max-steps", "30", "--workers", "2"),
        ("train-vae", "--data", str(data), "--out", str(run / "vae.pt"), "--epochs", "1"),
        ("train-models", "--data", str(data), "--vae", str(run / "vae.pt"),
         "--out", str(run / "bundle.pt"), "--epochs", "2"),
        ("figures", "--bundle", str(run / "bundle.pt"), "--out", str(run / "fig")),
    ]
    for args in steps:
        r = dualm(*args, "--no-progress" if args[0] != "figures" else "--frames=4")
        assert r.returncode == 0, f"{args[0]}: {r.stderr[-2000:]}"
    coverage = json.loads((data / "coverage.json").read_text())
    assert coverage["episodes"] == 4 and sum(coverage["frames_per_kind"].values()) > 0
    b = load_bundle(run / "bundle.pt")
    p = b.provenance
    assert p["stage"] == "complete" and p["dataset"]["frames"] == coverage["frames"]
    for name in ("state_model", "obs_model"):
        assert {"val_loss", "baseline_val_loss", "history"} <= set(p[name])
    assert len(p["vae"]["history"]) == 1 and p["vae"]["best_epoch"] == 1
    # The policy's input standardisation is measured on the data and travels in the bundle.
    inputs = b.policy_inputs
    assert inputs.measured and inputs.n_in == 14 + 16 + 28 + 32
    assert inputs.shift.tolist() == pytest.approx(p["policy_inputs"]["mean"])
    assert inputs.scale.tolist() == pytest.approx(p["policy_inputs"]["std"])
    assert float(inputs.scale.min()) >= MIN_STD
    assert load_bundle(run / "bundle.pt").policy_inputs.shift.equal(inputs.shift)
    assert sorted(f.name for f in (run / "fig").iterdir()) == [
        "fig3_convergence.png", "fig4_preprocessing.png", "fig5_observation_model.png",
        "fig6_random_latents.png",
    ]


def _linear_clock_config(tmp_path: Path) -> Path:
    """The fast preset as a --config file, still named "fast", with a linear policy with a clock
    and full CMA: settings only the file carries, which the shipped preset of that name must not
    replace."""
    from importlib import resources

    text = resources.files("dualm.common.presets").joinpath("fast.toml").read_text()
    text = text.replace('[policy]\nkind = "dualm"\nhidden = 32', '[policy]\nkind = "dualm"\nhidden = 0\nclock_period = 50')
    text = text.replace('cma = "sep"', 'cma = "full"')
    assert "clock_period = 50" in text and 'cma = "full"' in text
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("source", ["preset", "config"])
def test_cli_pipeline_tiny_budget(tmp_path, source):
    config = ("--config", str(_linear_clock_config(tmp_path))) if source == "config" else ()
    r = dualm("pipeline", *config, "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"),
              "--episodes", "3", "--max-steps", "25", "--vae-epochs", "1", "--model-epochs", "1",
              "--workers", "1", "--no-progress", "--evolve-seconds", "25", "--evolve-workers", "1",
              "--held-out-episodes", "4")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "model bundle:" in r.stdout and (tmp_path / "r" / "bundle.pt").is_file()
    summary = json.loads((tmp_path / "r" / "pipeline.json").read_text())
    assert set(summary["seconds"]) == {"collect", "train-vae", "train-models", "figures", "evolve",
                                       "total"}
    # Algorithm 1 step 4 ran over the service: generations logged, a checkpoint, a plot.
    evolution = summary["evolution"]
    run_dir = tmp_path / Path(evolution["run_dir"]).name
    assert evolution["generations"] >= 1 and Path(evolution["plot"]).is_file()
    assert (run_dir / "generations.jsonl").is_file() and any((run_dir / "checkpoints").iterdir())
    assert "evolution:" in r.stdout
    # ... and the walker was scored on the held-out terrains asked for, next to the baselines.
    report = json.loads((run_dir / "evaluate.json").read_text())
    assert report["seed_stream"] == "held-out" and len(report["seeds"]) == 4
    assert {"mean", "zero policy", "random actions"} <= set(report["policies"])
    assert all(p["episodes"] == 4 == len(p["returns"]) for p in report["policies"].values())
    # A config file's settings are the ones evolved, whatever its name.
    settings = json.loads((run_dir / "run.json").read_text())
    hidden, clock, cma = (0, 50, "full") if source == "config" else (32, 0, "sep")
    assert (settings["policy"]["hidden"], settings["policy"].get("clock_period", 0)) == (hidden, clock)
    assert settings["evolution"]["cma"] == cma


def test_cli_bad_inputs_are_one_line_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    cases = [
        (("train-vae", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "v.pt")),
         "data folder not found"),
        (("train-vae", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "v.pt")),
         "holds no shards"),
        (("collect", "--out", str(tmp_path / "c"), "--episodes", "0"), "must be positive"),
        (("train-models", "--data", str(tmp_path / "empty"), "--vae", str(tmp_path / "none.pt"),
          "--out", str(tmp_path / "b.pt")), "cannot read"),
    ]
    for args, fragment in cases:
        r = dualm(*args)
        assert r.returncode == 2, r.stderr
        assert fragment in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_policy_inputs_round_trip_and_change_the_hash(tiny_bundle_path, tmp_path):
    from dualm.common.policy_inputs import CLIP

    b = load_bundle(tiny_bundle_path)
    assert not b.policy_inputs.measured  # an untrained bundle feeds the policy raw inputs
    x = torch.randn(200, b.policy_inputs.n_in) * 3 + 1
    b.policy_inputs.fit(x)
    b.save(tmp_path / "std.pt")
    back = load_bundle(tmp_path / "std.pt")
    assert back.sha256 != b.sha256  # the standardisation is part of the content hash
    assert back.policy_inputs.shift.equal(b.policy_inputs.shift)
    assert back.policy_inputs.scale.equal(b.policy_inputs.scale)
    y = back.policy_inputs(x)
    assert y.abs().max() <= CLIP and abs(float(y.mean())) < 0.1
    assert back.policy_inputs(x[:, :30]).shape == (200, 30)  # the S-and-O policy's prefix


def test_version_1_bundles_still_load_with_raw_inputs(tiny_bundle_path, tmp_path):
    import io

    payload = torch.load(io.BytesIO(tiny_bundle_path.read_bytes()), weights_only=True)
    del payload["weights"]["policy_inputs"]
    payload["format_version"] = 1
    payload["sha256"] = bundle_module.content_sha256(payload["preset"], payload["provenance"],
                                                     payload["weights"], version=1)
    torch.save(payload, tmp_path / "v1.pt")
    old = load_bundle(tmp_path / "v1.pt")
    assert not old.policy_inputs.measured and old.sha256 == payload["sha256"]


def test_a_bundle_written_before_the_encoder_runtime_existed_reads_as_torch(tiny_bundle_path,
                                                                            tmp_path):
    """The committed bundles have no ``vae.runtime`` in their preset: they must replay on torch,
    as they were scored; the shipped presets' new bundles name onnxruntime."""
    import io

    payload = torch.load(io.BytesIO(tiny_bundle_path.read_bytes()), weights_only=True)
    assert payload["preset"]["vae"]["runtime"] == "onnxruntime"  # the fast preset's choice
    del payload["preset"]["vae"]["runtime"]
    payload["preset"]["evolution"]["popsize"] = 16  # the defaults of its day
    payload["sha256"] = bundle_module.content_sha256(payload["preset"], payload["provenance"],
                                                     payload["weights"])
    torch.save(payload, tmp_path / "old.pt")
    old = load_bundle(tmp_path / "old.pt")
    assert old.preset.vae.runtime == "torch" and old.sha256 == payload["sha256"]
    # Still a bundle of the shipped preset: today's evolution defaults, its own runtime.
    from dualm.common.config import load_preset, with_current_evolution
    from dualm.pretrain.train_models import check_vae_sections

    current = with_current_evolution(old.preset)
    assert current.evolution == load_preset("fast").evolution and current.vae.runtime == "torch"
    check_vae_sections(old, tmp_path / "old.pt", load_preset("fast"))  # the same VAE: no error
