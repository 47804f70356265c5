"""Procedural and image textures: deterministic, varied, cached atomically, sampled from rng."""

import cv2
import numpy as np
import pytest

from cnsdata.errors import UserError
from cnsdata.sim.textures import (
    PATTERNS,
    TextureConfig,
    TextureSpec,
    make_texture,
    pybullet_data_images,
    sample_texture,
    texture_path,
)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CNSDATA_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("pattern", PATTERNS)
def test_pattern_is_deterministic_and_seed_dependent(pattern):
    a = make_texture(TextureSpec(pattern=pattern, seed=7, size=64))
    b = make_texture(TextureSpec(pattern=pattern, seed=7, size=64))
    c = make_texture(TextureSpec(pattern=pattern, seed=8, size=64))
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_patterns_are_varied_not_flat():
    means = []
    for pattern in PATTERNS:
        for seed in range(5):
            img = make_texture(TextureSpec(pattern=pattern, seed=seed, size=64)).astype(np.float64)
            assert img.std() > 3.0, (pattern, seed)  # carries some structure
            means.append(img.mean((0, 1)))
    # Colours differ across draws: the mean colours spread over a good part of the cube.
    assert np.ptp(np.array(means), axis=0).min() > 60


def test_texture_path_is_a_lossless_cached_png(tmp_path):
    spec = TextureSpec(pattern="cells", seed=3, size=32)
    path = texture_path(spec)
    assert path.startswith(str(tmp_path / "cache"))
    img = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
    assert np.array_equal(img, make_texture(spec))
    assert texture_path(spec) == path
    leftovers = [p for p in (tmp_path / "cache" / "textures").iterdir() if p.suffix != ".png"]
    assert leftovers == []


def test_image_textures_resolve_to_files():
    images = pybullet_data_images()
    assert "checker_blue.png" in images and len(images) > 10
    spec = TextureSpec(kind="pybullet_data", path="checker_blue.png")
    assert make_texture(spec).ndim == 3
    assert texture_path(spec).endswith("checker_blue.png")
    with pytest.raises(UserError, match="not found"):
        texture_path(TextureSpec(kind="image", path="/nonexistent/x.png"))


def test_sample_texture_follows_weights_and_rng(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((8, 8, 3), 40 * i, np.uint8))
    only_folder = TextureConfig(procedural_weight=0.0, pybullet_data_images=False, image_folders=(str(folder),))
    drawn = {sample_texture(np.random.default_rng(s), only_folder).path for s in range(40)}
    assert drawn == {str((folder / f"{i}.png").resolve()) for i in range(3)}
    only_proc = TextureConfig(procedural_weight=1.0)
    assert all(sample_texture(np.random.default_rng(s), only_proc).kind == "procedural" for s in range(20))
    mixed = TextureConfig(procedural_weight=0.5)
    kinds = [sample_texture(np.random.default_rng(s), mixed).kind for s in range(200)]
    assert 60 < kinds.count("procedural") < 140 and "pybullet_data" in kinds
    a = [sample_texture(np.random.default_rng(5), mixed) for _ in range(2)]
    assert a[0] == a[1]


def test_empty_image_folder_is_a_user_error(tmp_path):
    cfg = TextureConfig(procedural_weight=0.0, image_folders=(str(tmp_path),))
    with pytest.raises(UserError, match="no png"):
        sample_texture(np.random.default_rng(0), cfg)


@pytest.mark.parametrize("kwargs, field", [({"procedural_weight": 1.5}, "procedural_weight"),
                                           ({"size": 4}, "size"), ({"image_folders": "x"}, "image_folders")])
def test_texture_config_validates(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TextureConfig(**kwargs)


def test_texture_spec_round_trip():
    for spec in (TextureSpec(pattern="blobs", seed=11, size=128), TextureSpec(kind="image", path="/a/b.png")):
        assert TextureSpec.from_dict(spec.to_dict()) == spec


def test_cache_key_changes_with_the_generator_version(monkeypatch):
    import cnsdata.sim.textures as textures

    spec = TextureSpec(pattern="noise", seed=1, size=32)
    before = spec.key()
    monkeypatch.setattr(textures, "GENERATOR_VERSION", textures.GENERATOR_VERSION + 1)
    assert spec.key() != before  # stale cached pixels of an older generator are never served


def test_large_image_textures_are_shrunk_copies_small_ones_the_originals(tmp_path):
    big = np.random.default_rng(0).integers(0, 255, (600, 1200, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "big.png"), big)
    cv2.imwrite(str(tmp_path / "small.png"), big[:100, :200])
    spec = TextureSpec(kind="image", path=str(tmp_path / "big.png"))
    assert texture_path(spec) == str(tmp_path / "big.png")  # no limit: the original
    fitted = texture_path(spec, max_side=300)
    assert fitted.startswith(str(tmp_path / "cache"))
    img = cv2.imread(fitted)
    assert img.shape == (150, 300, 3)  # aspect kept
    ref = cv2.resize(big, (300, 150), interpolation=cv2.INTER_AREA)  # independent: what it must hold
    assert np.array_equal(img, ref)
    assert texture_path(spec, max_side=300) == fitted  # cached
    small = TextureSpec(kind="image", path=str(tmp_path / "small.png"))
    assert texture_path(small, max_side=300) == str(tmp_path / "small.png")
