"""LoaderConfig.from_recipe: the one path from a training recipe to the loader's settings."""

from pathlib import Path

from cnstrain.data import AugmentConfig, LoaderConfig
from cnstrain.recipe import load_train_recipe

TINY_P = Path(__file__).resolve().parents[2] / "recipes/train/tiny-P.toml"


def test_one_source_has_no_weights_and_zero_epoch_samples_is_none():
    r = load_train_recipe(TINY_P, ['data.sources=[{path="a", weight=3.0}]', "data.epoch_samples=0", "data.augment=true",
                                   "model.image_size=32", "train.batch_size=5", "train.seed=7"])
    c = LoaderConfig.from_recipe(r)
    assert c.datasets == ("a",) and c.weights is None and c.epoch_samples is None
    assert (c.batch_size, c.seed, c.image_size, c.augment, c.matches) == (5, 7, (32, 32), AugmentConfig(), None)


def test_several_sources_keep_their_weights_and_matches_give_the_patch_grid():
    r = load_train_recipe(TINY_P, ['data.sources=[{path="a", weight=2.0}, {path="b"}]', "data.epoch_samples=40",
                                   "data.augment=false", "data.skip_corrupt=true", "loss.matching=0.5", "model.image_size=64"])
    c = LoaderConfig.from_recipe(r)
    assert c.datasets == ("a", "b") and c.weights == (2.0, 1.0) and c.epoch_samples == 40
    assert c.augment is None and c.skip_corrupt and c.matches == (64 // r.model.patch,) * 2
