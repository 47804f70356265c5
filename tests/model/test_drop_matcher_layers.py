"""scripts/drop_matcher_layers.py: a model's weights with its matcher cut to its first K layers
load, whole, into the network of the cut config (train.init_from's check), and hold exactly
the source's tensors; a K the source has not is one line and exit 2, nothing written."""

import importlib.util
from pathlib import Path

import pytest
import torch

from cnstrain.model import CNSNet, ModelConfig
from cnstrain.model.serialization import read_model_config, save_model
from cnstrain.train.start import init_weights

ROOT = Path(__file__).resolve().parents[2]
SMALL = dict(image_size=32, width=32, depth=1, heads=2, anchors=2, fine_width=8, controller_width=32, controller_depth=1)


def script():
    spec = importlib.util.spec_from_file_location("drop_matcher_layers", ROOT / "scripts/drop_matcher_layers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cut_weights_are_the_sources_first_layers_and_fit_the_cut_model(tmp_path):
    torch.manual_seed(0)
    src = CNSNet(ModelConfig(**SMALL, matching_layers=("self", "cross", "self", "cross")))
    save_model(src, tmp_path / "src/model.safetensors")
    assert script().main([str(tmp_path / "src"), str(tmp_path / "cut"), "--keep", "2"]) == 0
    cut_file = tmp_path / "cut/model.safetensors"
    assert read_model_config(cut_file).matching_layers == ("self", "cross")
    torch.manual_seed(1)
    dst = CNSNet(ModelConfig(**SMALL, matching_layers=("self", "cross")))
    assert init_weights(dst, str(cut_file)) == []  # every module found whole
    own, source = dst.state_dict(), src.state_dict()
    assert set(own) == {k for k in source if not k.startswith(("matcher.layers.2.", "matcher.layers.3."))}
    assert all(torch.equal(own[k], source[k]) for k in own)
    # the full source does not fit the cut model: what the script is for
    with pytest.raises(Exception, match="init_from"):
        init_weights(CNSNet(ModelConfig(**SMALL, matching_layers=("self", "cross"))), str(tmp_path / "src"))


def test_a_layer_count_the_source_has_not_is_one_line_and_nothing_written(tmp_path, capsys):
    save_model(CNSNet(ModelConfig(**SMALL, matching_layers=("self", "cross"))), tmp_path / "src/model.safetensors")
    assert script().main([str(tmp_path / "src"), str(tmp_path / "cut"), "--keep", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--keep must be 1..2" in err[0] and "model.safetensors" in err[0]
    assert not (tmp_path / "cut").exists()
    assert script().main([str(tmp_path / "nope"), str(tmp_path / "cut"), "--keep", "1"]) == 2
    assert "nope" in capsys.readouterr().err
