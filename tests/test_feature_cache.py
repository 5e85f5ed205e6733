"""The conditioning-feature cache: exact reuse, staleness keys, and training through it."""

import numpy as np
import pytest
import torch

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_prefflow.base import resolve_base
from lerobot_prefflow.feature_cache import ConditioningCache, cache_key, dataset_revision

from .conftest import make_policy


@pytest.fixture(scope="module")
def dataset(pairs_dir):
    return LeRobotDataset("local/pairs", root=pairs_dir)


def _batch(dataset, rows, pre):
    items = [dataset[i] for i in rows]
    batch = torch.utils.data.default_collate(items)
    return pre(batch)


def _losses_and_grads(policy, batch):
    policy.scorer.zero_grad()
    torch.manual_seed(0)  # the anchor noise
    loss, logs = policy(batch)
    loss.backward()
    return logs, {k: p.grad.clone() for k, p in policy.scorer.named_parameters()}


def test_float32_cache_reproduces_losses_and_gradients(base_dir, dataset, processors, tmp_path):
    plain = make_policy(base_dir)
    cached = make_policy(base_dir, use_feature_cache=True, feature_cache_dtype="float32",
                         feature_cache_dir=str(tmp_path))
    cached._feature_cache = cached._open_feature_cache(resolve_base(str(base_dir)), cached.config.base_fingerprint,
                                                       dataset.meta)
    cached.scorer.load_state_dict(plain.scorer.state_dict())
    pre, _ = processors
    batch = _batch(dataset, [0, 3, 9, 17, 20, 31], pre)
    encodes = cached.backbone.prefix_encodes
    logs_a, grads_a = _losses_and_grads(plain, batch)
    logs_b, grads_b = _losses_and_grads(cached, batch)
    assert cached.backbone.prefix_encodes == encodes  # the cached step never ran the base
    for key in ("loss", "loss_pref", "loss_cap", "loss_zero", "grad_norm_pairs", "grad_norm_anchors_noisy"):
        assert logs_b[key] == pytest.approx(logs_a[key], rel=1e-5, abs=1e-7)
    for name, grad in grads_a.items():
        torch.testing.assert_close(grads_b[name], grad, rtol=1e-4, atol=1e-7)


def test_float16_cache_is_close_and_half_the_size(base_dir, dataset, tmp_path):
    policy = make_policy(base_dir, use_feature_cache=True, feature_cache_dir=str(tmp_path))
    cache = policy._open_feature_cache(resolve_base(str(base_dir)), policy.config.base_fingerprint, dataset.meta)
    assert cache.meta["dtype"] == "float16" and cache.meta["frames"] == len(dataset)
    p, d = cache.meta["tokens"], cache.meta["dim"]
    assert cache.bytes_per_frame == p * d * 2 + p
    assert (cache.directory / "tokens.bin").stat().st_size == len(dataset) * p * d * 2
    tokens, mask = cache.lookup(torch.tensor([5]))
    assert tokens.dtype == torch.float32 and mask.dtype == torch.bool and tokens.shape == (1, p, d)
    # a second open reuses the files instead of rebuilding them
    mtime = (cache.directory / "tokens.bin").stat().st_mtime_ns
    again = policy._open_feature_cache(resolve_base(str(base_dir)), policy.config.base_fingerprint, dataset.meta)
    assert (again.directory / "tokens.bin").stat().st_mtime_ns == mtime


def test_cache_key_changes_with_base_features_and_dataset(base_dir, other_base_dir, pairs_dir, tmp_path):
    from lerobot_prefflow.base import fingerprint_weights

    fp = fingerprint_weights(base_dir / "model.safetensors")
    fp_other = fingerprint_weights(other_base_dir / "model.safetensors")
    key = cache_key(fp, base_dir, "prefix_hidden_states", pairs_dir, "float16")
    assert key == cache_key(fp, base_dir, "prefix_hidden_states", pairs_dir, "float16")
    assert key != cache_key(fp_other, other_base_dir, "prefix_hidden_states", pairs_dir, "float16")
    assert key != cache_key(fp, base_dir, "prefix_embeddings", pairs_dir, "float16")
    assert key != cache_key(fp, base_dir, "prefix_hidden_states", pairs_dir, "float32")
    # editing the dataset (here: its stats) changes its revision, so a stale cache is never used
    import shutil

    copy = tmp_path / "pairs_copy"
    shutil.copytree(pairs_dir, copy)
    rev = dataset_revision(copy)
    stats = copy / "meta" / "stats.json"
    stats.write_text(stats.read_text() + " ")
    assert dataset_revision(copy) != rev


def test_cache_rows_follow_the_dataset_index(base_dir, dataset, processors, tmp_path):
    policy = make_policy(base_dir, use_feature_cache=True, feature_cache_dtype="float32",
                         feature_cache_dir=str(tmp_path))
    cache = policy._open_feature_cache(resolve_base(str(base_dir)), policy.config.base_fingerprint, dataset.meta)
    pre, _ = processors
    batch = _batch(dataset, [7, 2], pre)
    encoded = policy.backbone.encode(batch)
    tokens, mask = cache.lookup(batch["index"])
    torch.testing.assert_close(tokens, encoded.tokens, rtol=1e-5, atol=1e-6)
    assert torch.equal(mask, encoded.mask)
    assert isinstance(ConditioningCache(cache.directory).tokens, np.memmap)


@pytest.fixture(scope="module")
def video_pairs_dir(tmp_path_factory):
    from lerobot_prefflow.data.synthetic import write_synthetic_pairs_dataset

    from .conftest import ACTION_DIM, CAMERAS, STATE_DIM

    root = tmp_path_factory.mktemp("video_pairs") / "pairs"
    write_synthetic_pairs_dataset(root, camera_keys=tuple(CAMERAS), state_dim=STATE_DIM, action_dim=ACTION_DIM,
                                  episodes=2, use_videos=True)
    return root


def test_lerobot_train_frames_skip_video_decoding_with_the_cache(base_dir, video_pairs_dir, processors, tmp_path):
    """Built by lerobot's factory as lerobot-train builds it, the cached policy stops the training dataset from
    decoding its cameras; the loss on those image-less frames equals the uncached loss on full frames."""
    from lerobot.policies.factory import make_policy as lerobot_make_policy

    from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig

    full = LeRobotDataset("local/pairs", root=video_pairs_dir)
    train_set = LeRobotDataset("local/pairs", root=video_pairs_dir)
    cameras = list(train_set.meta.video_keys)
    assert len(cameras) == 2 and all(key in train_set[0] for key in cameras)
    config = PrefflowConfig(base_path=str(base_dir), device="cpu", push_to_hub=False, use_feature_cache=True,
                            feature_cache_dtype="float32", feature_cache_dir=str(tmp_path))
    cached = lerobot_make_policy(config, ds_meta=train_set.meta)
    assert train_set.meta.video_keys == [] and not any(key in train_set[0] for key in cameras)
    assert all(key in cached.config.input_features for key in cameras)  # the policy's features are unchanged
    assert LeRobotDataset("local/pairs", root=video_pairs_dir).meta.video_keys == cameras  # nothing on disk changed

    plain = make_policy(base_dir)
    plain.scorer.load_state_dict(cached.scorer.state_dict())
    pre, _ = processors
    rows = [0, 3, 9, 12, 15]
    logs_plain, _ = _losses_and_grads(plain, _batch(full, rows, pre))
    logs_cached, _ = _losses_and_grads(cached, _batch(train_set, rows, pre))
    assert logs_cached["n_pairs"] == logs_plain["n_pairs"] > 0
    assert logs_cached["loss"] == pytest.approx(logs_plain["loss"], rel=1e-5, abs=1e-7)
