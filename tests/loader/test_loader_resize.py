"""Streaming loader: resizing keeps the projection of a known point (K rescaled with the
image); augmentations are a pure function of (seed, epoch, sample)."""

import numpy as np
import pytest

from cnsdata.dataset.manifest import Manifest, ShardEntry, add_shard
from cnsdata.dataset.shards import Sample, ShardWriter, encode_image
from cnsdata.geometry import Intrinsics
from cnstrain.data import AugmentConfig, LoaderConfig, ShardStream, StreamLoader
from cnstrain.data.augment import augment_image, sample_rng

K_STORED = Intrinsics(fx=80.0, fy=70.0, cx=47.0, cy=31.5, width=96, height=64)
POINT = np.array([[0.1, -0.05, 1.0], [-0.2, 0.1, 1.25]])  # camera frame (metres)
SIGMA = 3.0  # blob radius in stored pixels


def blob_image(K, points, sigma):
    """Gaussian blobs centred on the projections (pixel centres at i + 0.5), one per channel."""
    u, v = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    img = np.zeros((K.height, K.width, 3), np.uint8)
    for c, (pu, pv) in enumerate(K.project(points)):
        img[..., c] = np.rint(255 * np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * sigma**2)))
    return img


def centroids(chw):
    """Intensity centroid (u, v) of each channel of a [3, H, W] image, pixel-centre convention."""
    c, h, w = chw.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    f = chw.astype(np.float64)
    return np.array([[(f[k] * u).sum() / f[k].sum(), (f[k] * v).sum() / f[k].sum()] for k in range(2)])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader-resize") / "ds"
    img = blob_image(K_STORED, POINT, SIGMA)
    manifest = Manifest("offline", {}, "test", {}, "unknown", "test")
    with ShardWriter(root / "shards" / "shard-00000.mcap", {"recipe_hash": "test"}) as w:
        for i in range(4):
            w.add_scene("scene-0", {"scene_id": "scene-0"})
            w.add(
                Sample(
                    index=i, sample_id=f"s{i}", scene_id="scene-0", split="train", d_star=1.0,
                    label=np.zeros(6), T_world_des=np.eye(4), T_world_cur=np.eye(4), K=K_STORED,
                    codec="png", desired_image=encode_image(img, "png"), current_image=encode_image(img, "png"),
                )
            )
    add_shard(root, ShardEntry("shard-00000.mcap", 4, w.sha256, 0), manifest)
    return root


@pytest.mark.parametrize("size", [(32, 48), (40, 60), (100, 144), (64, 96)])  # (height, width)
def test_resize_keeps_the_projection_of_a_known_point(dataset, size):
    batch = next(iter(StreamLoader(ShardStream(LoaderConfig((str(dataset),), batch_size=2, image_size=size), "train"))))
    assert tuple(batch["current"].shape) == (2, 3) + size
    K = batch["K"][0].numpy().astype(np.float64)
    expected = (K[:2, :2] @ (POINT[:, :2] / POINT[:, 2:]).T).T + K[:2, 2]
    # the stored image's blob sits where the stored K projects; after resizing, where the new K does
    np.testing.assert_allclose(centroids(batch["current"][0].numpy()), expected, atol=0.02)
    np.testing.assert_allclose(centroids(batch["desired"][1].numpy()), expected, atol=0.02)


def test_augmentation_replays_per_sample_and_epoch():
    img = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    cfg = AugmentConfig(blur_prob=0.5)
    a = augment_image(img, cfg, sample_rng(1, 0, 0, 5, 0))
    np.testing.assert_array_equal(a, augment_image(img, cfg, sample_rng(1, 0, 0, 5, 0)))
    for key in [(1, 1, 0, 5, 0), (1, 0, 1, 5, 0), (1, 0, 0, 6, 0), (1, 0, 0, 5, 1), (2, 0, 0, 5, 0)]:
        assert not np.array_equal(a, augment_image(img, cfg, sample_rng(*key)))
    assert a.dtype == np.uint8 and a.shape == img.shape


def test_augmented_stream_replays_and_differs_by_epoch(dataset):
    cfg = LoaderConfig((str(dataset),), batch_size=4, augment=AugmentConfig(), shuffle=False)
    a, b = ShardStream(cfg, "train"), ShardStream(cfg, "train")
    first = [next(iter(StreamLoader(s)))["current"].numpy() for s in (a, b)]
    np.testing.assert_array_equal(first[0], first[1])
    again = next(iter(StreamLoader(a)))["current"].numpy()  # epoch 1, same samples in the same order
    assert not np.array_equal(first[0], again)
    assert not np.array_equal(first[0][0], first[0][1])  # samples with the same pixels differ
