"""cnsdata.fileio's atomic writes: the new content lands whole, a failure keeps the old."""

import os
import stat

import pytest

from cnsdata.fileio import atomic_output, atomic_write_bytes, atomic_write_text


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("durable", [True, False])
def test_bytes_and_text_land_and_replace(tmp_path, durable):
    path = tmp_path / "sub" / "out.json"  # the folder is made
    assert atomic_write_bytes(path, b"first\n", durable=durable) == path
    assert path.read_bytes() == b"first\n"
    atomic_write_text(path, "zweite Zeile \u00e4\n", durable=durable)
    assert path.read_text(encoding="utf-8") == "zweite Zeile \u00e4\n"
    assert _names(path.parent) == ["out.json"]  # no temporary file left
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644  # readable by others, unlike mkstemp's


def test_failure_mid_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "manifest.json"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError, match="disk went away"):
        with atomic_output(path) as tmp:
            with open(tmp, "w") as f:
                f.write("half of the new")
            raise RuntimeError("disk went away")
    assert path.read_text() == "old\n"
    assert _names(tmp_path) == ["manifest.json"]


def test_a_writer_error_keeps_the_old_file(tmp_path):
    path = tmp_path / "data.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # write_bytes refuses after the file exists
    assert path.read_bytes() == b"old"
    assert _names(tmp_path) == ["data.bin"]


def test_interrupt_keeps_the_old_file(tmp_path):
    path = tmp_path / "a.txt"
    with pytest.raises(KeyboardInterrupt):
        with atomic_output(path) as tmp:
            tmp.write_text("partial")
            raise KeyboardInterrupt
    assert not path.exists()
    assert _names(tmp_path) == []


def test_temporary_name_is_hidden_with_the_suffix_asked(tmp_path):
    path = tmp_path / "scene.usda"
    with atomic_output(path, suffix=".tmp.usda") as tmp:
        assert tmp.parent == tmp_path
        assert tmp.name.startswith(".scene.usda.") and tmp.name.endswith(".tmp.usda")
        tmp.write_text("#usda 1.0\n")
    assert path.read_text() == "#usda 1.0\n"
    assert _names(tmp_path) == ["scene.usda"]
