"""The model bundle: one file with everything a worker needs to evaluate a policy (Algorithm 1, 4).

It holds the VAE (encoder and decoder), the state and observation LSTMs, the full preset (so the
policy's shape and the env are known), provenance (data set, losses, baselines, dates, seeds) and
a sha256 of its content. The file is a ``torch.save`` of a plain dict -- str, numbers, lists,
dicts and tensors only -- read back with ``torch.load(weights_only=True)``, so loading a bundle
never runs pickled code.

The sha256 covers the content, not the file's bytes: the format tag, the preset, the provenance
(canonical JSON) and every tensor (name, dtype, shape, raw bytes), in a fixed order. It is stored
in the file and recomputed on every load, so the bytes a worker fetches over the network are
checked against the hash it was told to expect (``bundle_from_bytes(data, expected_sha256=...)``).

Anything wrong with a bundle -- unreadable, truncated, wrong magic or format version, hash
mismatch, missing keys, wrong shapes -- raises :class:`BundleError` with a one-line message that
names the file and the problem.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dualm.common.atomic import write_atomic
from dualm.common.config import ConfigError, Preset, preset_from_dict
from dualm.common.dual_models import ObservationModel, StateModel
from dualm.common.errors import InvalidInput
from dualm.common.policy_inputs import PolicyInputs
from dualm.common.spaces import N_ACTION, N_STATE
from dualm.common.vae import VAE

MAGIC = "dualm-bundle"
FORMAT_VERSION = 2
"""2: adds ``policy_inputs`` (the standardisation of the policy's inputs)."""
NETWORKS = ("vae", "state_model", "obs_model", "policy_inputs")
READABLE_VERSIONS = (1, 2)
"""Version 1 bundles (no input standardisation) still load, with the identity transform."""


def _networks_of(version: int) -> tuple[str, ...]:
    return NETWORKS if version >= 2 else NETWORKS[:3]
REQUIRED_KEYS = ("magic", "format_version", "sha256", "preset", "provenance", "weights")


class BundleError(InvalidInput):
    """A bundle that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class ModelBundle:
    """The frozen networks of a bundle and what made them (eval mode, no gradients)."""

    preset: Preset
    """The full configuration the networks were built and trained with."""
    vae: VAE
    """Encoder f(.) and decoder, eq. (1)."""
    state_model: StateModel
    """P_sm, eq. (2)."""
    obs_model: ObservationModel
    """P_om, eq. (3)."""
    provenance: dict
    """Data set, frame count, losses and baselines, dates, seeds; ``stage`` says how far trained."""
    sha256: str
    """Hex sha256 of the content (see the module docstring)."""
    policy_inputs: PolicyInputs
    """Mean and std of the policy's inputs on the collected data (identity until measured)."""

    @property
    def networks(self) -> tuple[VAE, StateModel, ObservationModel, PolicyInputs]:
        return self.vae, self.state_model, self.obs_model, self.policy_inputs

    @property
    def n_params(self) -> int:
        """Parameter count of the bundle's policy config (``preset.policy``), section III.B."""
        from dualm.common.policy import policy_param_count

        return policy_param_count(self.preset.policy, self.preset)

    def to_bytes(self) -> bytes:
        return bundle_to_bytes(self.preset, self.networks, self.provenance)

    def save(self, path: str | Path) -> str:
        return save_bundle(self.preset, self.networks, self.provenance, path)


# ---------------------------------------------------------------------------------- construction
Networks = tuple[VAE, StateModel, ObservationModel, PolicyInputs]
"""The bundle's modules in the order of NETWORKS."""


def build_networks(preset: Preset) -> Networks:
    """Freshly initialised networks of the preset's sizes (uses torch's global RNG); the input
    standardisation starts as the identity."""
    vae = VAE(preset.env.image_shape, preset.vae)
    state_model = StateModel(N_STATE, N_ACTION, preset.models)
    obs_model = ObservationModel(preset.vae.n_z, N_ACTION, preset.models)
    m = preset.models
    inputs = PolicyInputs(N_STATE + preset.vae.n_z + m.state_hidden + m.obs_hidden)
    return vae, state_model, obs_model, inputs


def freeze(*modules: nn.Module) -> None:
    for m in modules:
        m.eval()
        m.requires_grad_(False)


def now_utc() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def build_untrained_bundle(preset: Preset, seed: int = 0) -> ModelBundle:
    """A bundle of freshly initialised networks (for tests and smoke runs), marked untrained."""
    with torch.random.fork_rng(devices=[]):  # leave the caller's RNG stream untouched
        torch.manual_seed(seed)
        nets = build_networks(preset)
    freeze(*nets)
    # No date: the same preset and seed give the same bundle, hash included.
    provenance = {"stage": "untrained", "trained": False, "seed": seed}
    sha = content_sha256(preset.to_dict(), _plain(provenance), _weights(nets))
    return _assemble(preset, nets, _plain(provenance), sha)


def _assemble(preset: Preset, nets: Networks, provenance: dict, sha: str) -> ModelBundle:
    vae, state_model, obs_model, inputs = nets
    return ModelBundle(preset, vae, state_model, obs_model, provenance, sha, inputs)


# ---------------------------------------------------------------------------------------- saving
def _plain(provenance: dict) -> dict:
    """Provenance as plain JSON types (what the file can hold and the hash reads)."""
    try:
        return json.loads(json.dumps(provenance, allow_nan=True))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bundle provenance must be plain JSON data: {exc}") from None


def _weights(nets: Networks) -> dict:
    return {name: {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
            for name, net in zip(NETWORKS, nets, strict=True)}


def content_sha256(preset: dict, provenance: dict, weights: dict[str, dict[str, torch.Tensor]],
                   version: int = FORMAT_VERSION) -> str:
    """sha256 over the format tag, preset, provenance and tensors in a canonical order."""
    h = hashlib.sha256()
    header = {"magic": MAGIC, "format_version": version, "preset": preset,
              "provenance": provenance}
    h.update(json.dumps(header, sort_keys=True).encode())
    for net in _networks_of(version):
        for key in sorted(weights[net]):
            t = weights[net][key].contiguous()
            h.update(f"{net}.{key}:{t.dtype}:{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _payload(preset: Preset, nets: Networks, provenance: dict) -> tuple[dict, str]:
    preset_dict, prov, weights = preset.to_dict(), _plain(provenance), _weights(nets)
    sha = content_sha256(preset_dict, prov, weights)
    payload = {"magic": MAGIC, "format_version": FORMAT_VERSION, "sha256": sha,
               "preset": preset_dict, "provenance": prov, "weights": weights}
    return payload, sha


def bundle_to_bytes(preset: Preset, nets: Networks, provenance: dict) -> bytes:
    """The bundle file's bytes (what a coordinator serves to workers)."""
    payload, _ = _payload(preset, nets, provenance)
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_bundle(preset: Preset, nets: Networks, provenance: dict, path: str | Path) -> str:
    """Write the bundle atomically (temp file, fsync, rename); returns its sha256."""
    payload, sha = _payload(preset, nets, provenance)
    write_atomic(path, lambda f: torch.save(payload, f))
    return sha


# --------------------------------------------------------------------------------------- loading
def load_bundle(path: str | Path, expected_sha256: str | None = None) -> ModelBundle:
    """Read and verify a bundle file (BundleError naming the file on any problem)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BundleError(f"bundle {path}: cannot read ({exc.strerror or exc})") from None
    return bundle_from_bytes(data, expected_sha256, source=str(path))


def bundle_from_bytes(
    data: bytes, expected_sha256: str | None = None, source: str = "<bytes>"
) -> ModelBundle:
    """Verify and build a bundle from its file bytes, e.g. as fetched over the network."""
    payload = _read_payload(data, source)
    sha = _check_sha(payload, expected_sha256, source)
    try:
        preset = preset_from_dict(payload["preset"])
    except (ConfigError, TypeError, AttributeError) as exc:
        raise BundleError(f"bundle {source}: bad preset: {exc}") from None
    try:
        nets = build_networks(preset)
    except ValueError as exc:
        raise BundleError(f"bundle {source}: preset does not build: {exc}") from None
    for name, net in zip(_networks_of(payload["format_version"]), nets):
        _load_weights(net, payload["weights"][name], f"bundle {source}: {name}")
    freeze(*nets)
    return _assemble(preset, nets, payload["provenance"], sha)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:120]}" if text else type(exc).__name__


def _read_payload(data: bytes, source: str) -> dict:
    if not data:
        raise BundleError(f"bundle {source}: empty file")
    if not data.startswith(b"PK"):  # torch.save writes a zip archive
        raise BundleError(f"bundle {source}: not a model bundle (not a torch.save archive; "
                          "bundles come from `dualm train-models` or `dualm pipeline`)")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's text here is a paragraph about weights_only; the point is what the file holds.
        raise BundleError(f"bundle {source}: holds objects other than plain data and tensors "
                          "(not a DualM bundle, or one from an untrusted source): refused") from None
    except Exception as exc:  # torch raises many types for bad bytes; all mean "not readable"
        raise BundleError(f"bundle {source}: unreadable, truncated or corrupt ({_first_line(exc)})") from None
    if not isinstance(payload, dict) or payload.get("magic") != MAGIC:
        raise BundleError(f"bundle {source}: not a DualM model bundle (magic {MAGIC!r} missing)")
    version = payload.get("format_version")
    if version not in READABLE_VERSIONS:
        raise BundleError(f"bundle {source}: format version {version!r}, this code reads "
                          f"versions {', '.join(map(str, READABLE_VERSIONS))}")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise BundleError(f"bundle {source}: missing key {missing[0]!r}")
    weights = payload["weights"]
    nets = _networks_of(version)
    if not isinstance(weights, dict) or any(not isinstance(weights.get(n), dict) for n in nets):
        raise BundleError(f"bundle {source}: weights must hold {', '.join(nets)}")
    if not isinstance(payload["preset"], dict) or not isinstance(payload["provenance"], dict):
        raise BundleError(f"bundle {source}: preset and provenance must be tables")
    return payload


def _check_sha(payload: dict, expected: str | None, source: str) -> str:
    try:
        sha = content_sha256(payload["preset"], payload["provenance"], payload["weights"],
                             payload["format_version"])
    except (AttributeError, TypeError, RuntimeError, ValueError) as exc:
        raise BundleError(f"bundle {source}: malformed content ({_first_line(exc)})") from None
    if sha != payload["sha256"]:
        raise BundleError(f"bundle {source}: sha256 mismatch (stored {str(payload['sha256'])[:12]}..., "
                          f"content {sha[:12]}...): the file was altered or damaged")
    if expected is not None and sha != expected:
        raise BundleError(f"bundle {source}: sha256 {sha[:12]}... is not the expected {expected[:12]}...")
    return sha


def _load_weights(net: nn.Module, weights: dict[str, Any], where: str) -> None:
    """Check names and shapes first, so a mismatch is one line, not torch's multi-line report."""
    own = net.state_dict()
    missing = sorted(set(own) - set(weights))
    if missing:
        raise BundleError(f"{where}: missing weight {missing[0]!r}")
    extra = sorted(set(weights) - set(own))
    if extra:
        raise BundleError(f"{where}: unexpected weight {extra[0]!r}")
    for key, value in weights.items():
        if not isinstance(value, torch.Tensor) or value.dtype != own[key].dtype:
            raise BundleError(f"{where}: weight {key!r} is not a {own[key].dtype} tensor")
        if value.shape != own[key].shape:
            raise BundleError(f"{where}: weight {key!r} has shape {tuple(value.shape)}, "
                              f"the preset needs {tuple(own[key].shape)}")
    net.load_state_dict(weights)
