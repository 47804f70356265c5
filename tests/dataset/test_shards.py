"""MCAP shards: round trip, determinism, atomicity, and corruption named by the reader."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cnsdata.dataset.manifest import Manifest, ShardEntry, add_shard, read_manifest
from cnsdata.errors import ShardError
from cnsdata.geometry import Intrinsics, make_pose, pbvs_velocity
from cnsdata.dataset.shards import (
    REQUIRED_TOPICS,
    SCHEMAS,
    Sample,
    ShardWriter,
    decode_image,
    encode_image,
    file_sha256,
    read_shard,
    read_shard_info,
)


def make_samples(n, codec="png", depth=False, seed=0):
    rng = np.random.default_rng(seed)
    K = Intrinsics.canonical(64)
    out = []
    for i in range(n):
        T_des = make_pose(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3))
        T_cur = make_pose(Rotation.random(random_state=100 + i).as_matrix(), rng.normal(size=3))
        imgs = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(2)]
        out.append(
            Sample(
                index=10 + i,
                sample_id=f"s{10 + i:06d}",
                scene_id=f"scene{i // 2}",
                split="train",
                d_star=0.7,
                label=pbvs_velocity(np.linalg.inv(T_des) @ T_cur),
                T_world_des=T_des,
                T_world_cur=T_cur,
                K=K,
                codec=codec,
                desired_image=encode_image(imgs[0], codec),
                current_image=encode_image(imgs[1], codec),
                desired_depth=rng.uniform(0.1, 2, (64, 64)).astype(np.float32) if depth else None,
                current_depth=rng.uniform(0.1, 2, (64, 64)).astype(np.float32) if depth else None,
                objects={"object_0": T_des},
            )
        )
    return out, imgs


def write(path, samples):
    with ShardWriter(path, {"recipe_hash": "abc", "renderer": "test"}) as w:
        for s in samples:
            w.add_scene(s.scene_id, {"scene_id": s.scene_id})
            w.add(s)
    return w.sha256


def test_round_trip(tmp_path):
    samples, _ = make_samples(5, depth=True)
    sha = write(tmp_path / "a.mcap", samples)
    assert sha == file_sha256(tmp_path / "a.mcap")
    back = list(read_shard(tmp_path / "a.mcap", decode_images=False))
    assert len(back) == 5
    for s, b in zip(samples, back):
        assert b.index == s.index and b.sample_id == s.sample_id and b.scene_id == s.scene_id
        assert b.desired_image == s.desired_image and b.current_image == s.current_image
        np.testing.assert_array_equal(b.T_world_des, s.T_world_des)
        np.testing.assert_array_equal(b.label, s.label)
        np.testing.assert_array_equal(b.current_depth, s.current_depth)
        np.testing.assert_allclose(b.objects["object_0"], s.T_world_des, atol=1e-12)
        assert b.K == s.K
    info = read_shard_info(tmp_path / "a.mcap")
    assert info.library.startswith("cnsv2-pipeline/")
    assert set(REQUIRED_TOPICS) <= set(info.channels)
    assert all(info.channels[t] == SCHEMAS[t] for t in info.channels)
    assert info.metadata["cnsv2.provenance"]["recipe_hash"] == "abc"
    assert set(info.scenes) == {"scene0", "scene1", "scene2"}


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_images_decode(tmp_path, codec):
    samples, _ = make_samples(2, codec=codec)
    write(tmp_path / "a.mcap", samples)
    b = list(read_shard(tmp_path / "a.mcap"))[-1]
    assert b.current_image.shape == (64, 64, 3) and b.current_image.dtype == np.uint8
    ref = decode_image(samples[-1].current_image)
    np.testing.assert_array_equal(b.current_image, ref)


def test_byte_identical_and_atomic(tmp_path):
    samples, _ = make_samples(4)
    assert write(tmp_path / "a.mcap", samples) == write(tmp_path / "b.mcap", samples)
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path / "c.mcap", {}) as w:
            w.add(samples[0])
            raise RuntimeError("killed")
    assert not (tmp_path / "c.mcap").exists() and not (tmp_path / "c.mcap.partial").exists()


def test_corruption_is_named(tmp_path):
    samples, _ = make_samples(6)
    write(tmp_path / "a.mcap", samples)
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "trunc.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardError, match="trunc.mcap"):
        list(read_shard(tmp_path / "trunc.mcap"))
    with pytest.raises(ShardError, match="trunc.mcap"):
        read_shard_info(tmp_path / "trunc.mcap")
    flipped = bytearray(data)
    mid = len(data) // 3
    flipped[mid : mid + 16] = bytes(b ^ 0xFF for b in flipped[mid : mid + 16])
    (tmp_path / "flip.mcap").write_bytes(bytes(flipped))
    with pytest.raises(ShardError, match="flip.mcap"):
        list(read_shard(tmp_path / "flip.mcap", validate_crcs=True))
    with pytest.raises(ShardError, match="missing"):
        list(read_shard(tmp_path / "nope.mcap"))


def test_manifest_add_and_read(tmp_path):
    m = Manifest(kind="offline", recipe={"a": 1}, recipe_hash="h", versions={}, git_revision="x", renderer="r", planned_shards=2)
    add_shard(tmp_path, ShardEntry("b.mcap", 3, "s2", 3), m)
    add_shard(tmp_path, ShardEntry("a.mcap", 3, "s1", 0))
    back = read_manifest(tmp_path)
    assert [s.name for s in back.shards] == ["a.mcap", "b.mcap"]
    assert back.num_samples == 6 and back.complete


@pytest.mark.parametrize("shape", [(1, 1, 3), (1, 9, 3), (7, 1, 3), (37, 53, 3), (128, 128, 3)])
def test_png_decodes_to_the_same_pixels_in_two_decoders(shape):
    """The project's PNG writer against OpenCV's and Pillow's readers (independent code)."""
    import io

    import cv2
    from PIL import Image

    rng = np.random.default_rng(sum(shape))
    rgb = rng.integers(0, 256, shape, dtype=np.uint8)
    rgb[: shape[0] // 2] //= 16  # smooth and noisy parts: both deflate paths
    data = encode_image(rgb, "png")
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1], rgb)
    with Image.open(io.BytesIO(data)) as im:
        assert im.mode == "RGB" and im.size == (shape[1], shape[0])
        np.testing.assert_array_equal(np.asarray(im), rgb)
    assert encode_image(rgb, "png") == data


def test_fast_png_path_equals_opencv_and_declines_other_images():
    import cv2

    from cnsdata.dataset.shards import decode_image
    from cnsdata.png import sub_png_rows, unfilter_sub

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (33, 47, 3), dtype=np.uint8)
    ours = encode_image(rgb, "png")
    rows = sub_png_rows(ours)
    assert rows is not None and rows.shape == (33, 47, 3)
    planes = np.zeros((3, 33, 47), np.uint8)
    unfilter_sub(rows, planes.transpose(1, 2, 0))  # the loader writes RGB planes this way
    np.testing.assert_array_equal(planes, rgb.transpose(2, 0, 1))
    np.testing.assert_array_equal(decode_image(ours), cv2.imdecode(np.frombuffer(ours, np.uint8), cv2.IMREAD_COLOR)[..., ::-1])
    # Another encoder's SUB-filtered png is this kind too, and decodes the same.
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    theirs = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])[1].tobytes()
    assert sub_png_rows(theirs) is not None
    np.testing.assert_array_equal(decode_image(theirs), rgb)
    # Not this kind: rows with the UP filter, a grey png, a jpeg, other bytes. The general
    # decoder takes the images and gives the same pixels as before.
    up = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP])[1].tobytes()
    grey = cv2.imencode(".png", bgr[..., 0])[1].tobytes()
    jpeg = encode_image(rgb, "jpeg")
    for other in (up, grey, jpeg, b"", b"not an image"):
        assert sub_png_rows(other) is None
    np.testing.assert_array_equal(decode_image(up), rgb)


def test_fast_png_path_refuses_damage():
    from cnsdata.png import sub_png_rows

    data = encode_image(np.random.default_rng(4).integers(0, 256, (16, 16, 3), dtype=np.uint8), "png")
    idat = data.index(b"IDAT")
    for bad in (
        data[:idat + 20] + bytes([data[idat + 20] ^ 0x40]) + data[idat + 21:],  # a flipped bit: CRC
        data[: len(data) - 20],  # truncated
    ):
        with pytest.raises(ValueError):
            sub_png_rows(bad)


def test_fast_png_path_leaves_unusual_files_to_opencv():
    import struct
    import zlib

    from cnsdata.png import _png_chunk, sub_png_rows

    rgb = np.random.default_rng(5).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    data = encode_image(rgb, "png")
    ihdr_end = 8 + 25
    iend = data.rindex(b"IEND") - 4
    # an unknown critical chunk before the image data
    odd = data[:ihdr_end] + _png_chunk(b"ABCD", b"x") + data[ihdr_end:]
    assert sub_png_rows(odd) is None
    # image data split in two chunks by an ancillary one
    idat_start = ihdr_end
    n = struct.unpack_from(">I", data, idat_start)[0]
    body = data[idat_start + 8 : idat_start + 8 + n]
    split = data[:ihdr_end] + _png_chunk(b"IDAT", body[:5]) + _png_chunk(b"tEXt", b"a\x00b") + _png_chunk(b"IDAT", body[5:]) + data[iend:]
    assert sub_png_rows(split) is None
    # the same split without the chunk between: fine, and the same pixels
    joined = data[:ihdr_end] + _png_chunk(b"IDAT", body[:5]) + _png_chunk(b"IDAT", body[5:]) + data[iend:]
    rows = sub_png_rows(joined)
    assert rows is not None and np.array_equal(np.cumsum(rows, axis=1, dtype=np.uint8), rgb)
    # image data longer than the header says: OpenCV decides (it reads what it needs)
    filtered = np.concatenate([np.ones((6, 1), np.uint8), np.zeros((6, 15), np.uint8)], axis=1).tobytes()
    longer = data[:ihdr_end] + _png_chunk(b"IDAT", zlib.compress(filtered + b"\x01" + bytes(15))) + data[iend:]
    assert sub_png_rows(longer) is None
    with pytest.raises(ValueError):
        encode_image(np.zeros((0, 4, 3), np.uint8), "png")
