"""Conditioning-feature cache: the frozen base's conditioning tokens for every frame of a pairs dataset.

The base is frozen, so Z_s of a frame never changes while the scorer trains; computing it once turns a training
step into a scorer-only step. Tokens are stored memory-mapped (float16 by default, float32 for exact reuse), one
row per dataset frame, addressed by the dataset's global `index`. The cache folder is keyed by the base's weight
fingerprint, its processors, the feature source and a revision hash of the dataset, so a stale cache is never
used: any change produces a new key and a new cache.

Disk cost per frame is P × D × bytes: for real pi05 (3 cameras × 256 image tokens + 200 language tokens, D = 2048)
that is 968 × 2048 × 2 B ≈ 3.8 MiB in float16; for the simulated benchmark's pi05_small (3 × 16 + 96 tokens,
D = 64) it is 18 KiB.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .atomic import partial_sibling, replace_folder

CACHE_VERSION = 1


def default_cache_root() -> Path:
    return Path(os.environ.get("PREFFLOW_CACHE", Path.home() / ".cache" / "lerobot-prefflow")) / "features"


def dataset_revision(root: Path) -> str:
    """Hash of a local dataset's metadata and data-file sizes/mtimes: changes whenever its frames can change."""
    root = Path(root)
    digest = hashlib.sha256()
    for rel in ("meta/info.json", "meta/stats.json"):
        path = root / rel
        if path.is_file():
            digest.update(path.read_bytes())
    for path in sorted((root / "data").rglob("*.parquet")) + sorted((root / "videos").rglob("*.mp4")):
        stat = path.stat()
        digest.update(f"{path.relative_to(root)}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:16]


def cache_key(base_fingerprint: str, base_dir: Path, feature_source: str, dataset_root: Path, dtype: str) -> str:
    processors = b"".join((Path(base_dir) / name).read_bytes() for name in
                          ("policy_preprocessor.json", "config.json") if (Path(base_dir) / name).is_file())
    blob = json.dumps([CACHE_VERSION, base_fingerprint, hashlib.sha256(processors).hexdigest(), feature_source,
                       dataset_revision(dataset_root), dtype]).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


class ConditioningCache:
    """Read side: `lookup(index)` → (tokens (B, P, D) float32, mask (B, P) bool)."""

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        meta = json.loads((self.directory / "meta.json").read_text())
        self.meta = meta
        n, p, d = meta["frames"], meta["tokens"], meta["dim"]
        self.tokens = np.memmap(self.directory / "tokens.bin", dtype=meta["dtype"], mode="r", shape=(n, p, d))
        self.mask = np.memmap(self.directory / "mask.bin", dtype=np.bool_, mode="r", shape=(n, p))

    def lookup(self, index: Tensor, device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
        rows = index.reshape(-1).cpu().numpy()
        tokens = torch.from_numpy(np.ascontiguousarray(self.tokens[rows])).to(device=device, dtype=torch.float32)
        mask = torch.from_numpy(np.ascontiguousarray(self.mask[rows])).to(device)
        return tokens, mask

    def covers(self, dataset_meta) -> bool:
        """Whether every frame of the dataset described by `dataset_meta` has a row here."""
        return int(self.meta["frames"]) == int(dataset_meta.total_frames)

    @property
    def bytes_per_frame(self) -> int:
        return self.meta["tokens"] * self.meta["dim"] * np.dtype(self.meta["dtype"]).itemsize + self.meta["tokens"]


def stop_decoding_videos(dataset_meta) -> list[str]:
    """Drop the video features from a dataset's metadata so that its frames are read without decoding them.

    With the cache on, a training step reads the conditioning tokens by frame index and never looks at the
    cameras, yet LeRobotDataset decodes every video stream of every frame it returns (about 90 % of a scorer step
    on the simulated benchmark). lerobot-train hands the policy the same metadata object its dataset reads with,
    so removing the video keys there stops the decoding. The policy's input features were taken from the
    metadata before, and nothing is written back to disk. Returns the keys removed.
    """
    features = dataset_meta.features  # the live dict the dataset reader consults
    removed = [key for key, feature in features.items() if feature.get("dtype") == "video"]
    for key in removed:
        del features[key]
    return removed


@torch.no_grad()
def build_cache(directory: Path, backbone, preprocessor, dataset, dtype: str = "float16", batch_size: int = 32,
                progress: bool = True) -> ConditioningCache:
    """Encode every frame of `dataset` once with the frozen base and write the cache atomically."""
    from tqdm import tqdm

    directory = Path(directory)
    if (directory / "meta.json").is_file():
        return ConditioningCache(directory)
    tmp = partial_sibling(directory)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    n = len(dataset)
    tokens = mask = None
    for batch in tqdm(loader, desc="prefflow: caching conditioning features", disable=not progress, unit="batch"):
        # As lerobot-train presents frames: uint8 cameras → float in [0, 1], then the base's preprocessor.
        batch = {k: (v.float() / 255 if isinstance(v, Tensor) and v.dtype == torch.uint8 else v)
                 for k, v in batch.items()}
        index = batch["index"].reshape(-1).numpy()
        encoded = backbone.encode(preprocessor(batch))
        if tokens is None:
            p, d = encoded.tokens.shape[1:]
            tokens = np.memmap(tmp / "tokens.bin", dtype=dtype, mode="w+", shape=(n, p, d))
            mask = np.memmap(tmp / "mask.bin", dtype=np.bool_, mode="w+", shape=(n, p))
        tokens[index] = encoded.tokens.cpu().numpy().astype(dtype)
        mask[index] = encoded.mask.cpu().numpy()
    tokens.flush()
    mask.flush()
    (tmp / "meta.json").write_text(json.dumps({"frames": n, "tokens": int(tokens.shape[1]), "dim": int(tokens.shape[2]),
                                               "dtype": dtype, "version": CACHE_VERSION}))
    replace_folder(tmp, directory)
    return ConditioningCache(directory)
