"""ModelConfig: defaults are valid, each bad value is a ValueError naming its field, and the
dict form (TOML, saved JSON) round-trips."""

import pytest

from cnstrain.model import ModelConfig

BAD = [
    ("image_size", 100), ("image_size", 0), ("patch", -16), ("width", 130), ("depth", 0), ("heads", 1.5),
    ("anchors", True), ("temperature", 0.0), ("mlp_ratio", -1.0), ("controller_width", 36),
    ("representation", "Q"), ("matching_layers", ("self", "both")), ("freeze_backbone", "yes"),
    ("pretrained_kind", "radio"), ("pretrained_backbone", None), ("rope_theta", 0),
]


def test_defaults_are_valid():
    c = ModelConfig()
    assert c.representation == "P" and c.image_size % c.patch == 0


@pytest.mark.parametrize("field,value", BAD)
def test_bad_value_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"ModelConfig.{field}"):
        ModelConfig(**{field: value})


def test_dict_round_trip_and_lists():
    c = ModelConfig.from_dict({"matching_layers": ["self", "cross", "cross"], "anchors": 16})
    assert c.matching_layers == ("self", "cross", "cross")
    assert ModelConfig.from_dict(c.to_dict()) == c


def test_unknown_key():
    with pytest.raises(ValueError, match="unknown ModelConfig field.*anchor"):
        ModelConfig.from_dict({"anchor": 8})
