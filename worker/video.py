"""Videos of a policy walking: gymnasium's colour view of held-out episodes, with overlays.

The episodes run through the rollout engine (one slot, the same fixed kernels as everywhere), so
the return shown is the one `dualm evaluate` reports for that seed. Frames are written with
OpenCV's ``VideoWriter`` (``.mp4``, codec mp4v) or Pillow (``.gif``), both maintained libraries
the project already depends on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from dualm.common.config import PolicyConfig
from dualm.common.errors import InvalidInput

GIF_EVERY = 3
"""A GIF keeps every third frame (about 17 frames/s), which keeps it a few MB."""


def episode_frames(bundle, policy: PolicyConfig, params: np.ndarray, seed: int, label: str = ""):
    """Yield the colour frames [400, 600, 3] of one full episode, return and step overlaid."""
    from dualm.worker.engine import EpisodeTask, RolloutEngine

    engine = RolloutEngine(bundle, policy, slots=1, render=True)
    engine.submit(EpisodeTask(0, params, int(seed), full=True))
    env = engine.envs[0]
    step, total, done = 0, 0.0, False
    while not done:
        frame = env.render()
        yield _overlay(frame, f"{label} seed {seed}", f"step {step:4d}  return {total:6.2f}")
        finished = engine.step()
        step += 1
        total = finished[0].episode_return if finished else engine.partial_return(0)
        done = bool(finished)
    final = env.render()
    for _ in range(15):  # hold the last frame for half a second
        yield _overlay(final, f"{label} seed {seed}", f"step {step:4d}  return {total:6.2f}  (end)")


def _overlay(frame: np.ndarray, top: str, bottom: str) -> np.ndarray:
    img = np.ascontiguousarray(frame)
    for text, y in ((top, 22), (bottom, 46)):
        cv2.putText(img, text, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def record(bundle_path: str, policy: PolicyConfig, params: np.ndarray, seeds: Sequence[int],
           out: str | Path, title: str = "policy", fps: int = 50) -> Path:
    """Write the episodes of ``seeds`` one after the other to ``out`` (.mp4 or .gif)."""
    from dualm.common.bundle import load_bundle

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise InvalidInput(f"--video must end in .mp4 or .gif, got {out.name!r}")
    bundle = load_bundle(bundle_path)
    frames = (f for s in seeds for f in episode_frames(bundle, policy, params, s, title))
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":
        _write_mp4(frames, out, fps)
    else:
        _write_gif(frames, out, fps)
    return out


def _write_mp4(frames, out: Path, fps: int) -> None:
    writer = None
    try:
        for f in frames:
            if writer is None:
                h, w = f.shape[:2]
                writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise InvalidInput(f"OpenCV cannot write {out} (no mp4v encoder); try a .gif")
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        if writer is not None:
            writer.release()


def _write_gif(frames, out: Path, fps: int) -> None:
    """Every GIF_EVERY-th frame at 300x200 on one 64-colour palette, undithered: a pixel that does
    not change keeps its index, so Pillow stores each frame as its change from the one before
    (the text line and the walker; the whole frame only while the view scrolls). With a palette
    per frame, every frame was stored whole: 3.6 MB for two 2,000-step episodes."""
    from PIL import Image

    kept = [Image.fromarray(f).resize((300, 200)) for i, f in enumerate(frames) if i % GIF_EVERY == 0]
    if not kept:
        raise InvalidInput("no frames to write")
    # The palette comes from frames across the whole video: obstacles come into view later on.
    sample = kept[:: max(1, len(kept) // 16)]
    mosaic = Image.new("RGB", (300, 200 * len(sample)))
    for i, im in enumerate(sample):
        mosaic.paste(im, (0, 200 * i))
    palette = mosaic.quantize(colors=64)
    paletted = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in kept]
    paletted[0].save(out, save_all=True, append_images=paletted[1:], loop=0,
                     duration=int(1000 * GIF_EVERY / fps), optimize=True)
