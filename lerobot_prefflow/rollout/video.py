"""Videos of the insertion env: the cameras tiled side by side, written as H.264 mp4."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_prefflow.rollout.dataset import CAMERAS


def tile(pixels: dict, cameras=CAMERAS) -> np.ndarray:
    """The cameras side by side, one HWC uint8 image."""
    return np.concatenate([pixels[c] for c in cameras if c in pixels], axis=1)


def save_video(frames: list[np.ndarray] | np.ndarray, path: str | Path, fps: int = 30) -> Path:
    """Write HWC uint8 frames to an H.264 mp4 (PyAV; sizes are padded to even numbers)."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "18"}
        for f in frames:
            if (ph, pw) != (h, w):
                f = np.pad(f, ((0, ph - h), (0, pw - w), (0, 0)))
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path

