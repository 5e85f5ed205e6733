"""pi05_small's camera dropout masks every camera of a sample, only while training."""

import pytest
import torch

from lerobot_prefflow.policies.pi05_small.configuration_pi05_small import PI05SmallConfig

from lerobot_prefflow.policies.pi05_small.modeling_pi05_small import PI05SmallPolicy

from .conftest import CAMERAS


def _images(batch_size: int) -> dict:
    torch.manual_seed(0)
    return {key: torch.rand(batch_size, 3, 64, 64) for key in CAMERAS}


def test_camera_dropout_masks_whole_samples_in_training_only(base_dir):
    policy = PI05SmallPolicy.from_pretrained(base_dir)
    policy.config.camera_dropout = 0.5
    batch = _images(64)
    policy.train()
    torch.manual_seed(1)
    images, masks = policy._preprocess_images(batch)
    dropped = ~masks[0]
    assert 16 <= int(dropped.sum()) <= 48  # about half of 64 samples
    for key, img, mask in zip(CAMERAS, images, masks, strict=True):
        assert torch.equal(mask, masks[0])  # all cameras of a sample go together
        assert torch.all(img[dropped] == -1.0)  # pi05's empty-camera value
        assert torch.allclose(img[~dropped], batch[key][~dropped] * 2 - 1)  # the others are pi05's [-1, 1] images
    policy.eval()
    images, masks = policy._preprocess_images(batch)
    assert all(bool(m.all()) for m in masks)
    assert torch.allclose(images[0], batch[CAMERAS[0]] * 2 - 1)


def test_camera_dropout_is_validated():
    with pytest.raises(ValueError, match="camera_dropout"):
        PI05SmallConfig(camera_dropout=1.0)
