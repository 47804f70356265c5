"""cnsdata.fileio's atomic writes: the new content lands whole, a failure keeps the old and names
the file; a storage error at the command line is one line."""

import contextlib
import errno
import os
import resource
import signal
import stat

import pytest

from cnsdata.errors import report_user_errors
from cnsdata.fileio import atomic_output, atomic_write_bytes, atomic_write_text, save_figure, save_npz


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


@contextlib.contextmanager
def file_size_limit(nbytes: int):
    """A real write failure: files of this process may not grow past ``nbytes`` (RLIMIT_FSIZE;
    the write fails with EFBIG, as one on a full disk fails with ENOSPC), SIGXFSZ ignored."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


def test_a_write_the_disk_refuses_keeps_the_old_file_and_names_it(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_text(path, "old\n")
    with pytest.raises(OSError) as failed:
        with file_size_limit(1000):
            atomic_write_bytes(path, b"x" * 5000)
    assert failed.value.errno == errno.EFBIG and failed.value.filename == str(path)  # the write itself named none
    assert path.read_text() == "old\n"
    assert _names(tmp_path) == ["results.json"]


def test_figures_and_arrays_land_whole_or_not_at_all(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots()
    ax.plot(np.arange(100) ** 0.5)
    png = save_figure(fig, tmp_path / "plot.png", dpi=60)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # the format is the extension's
    arrays = {"a": np.arange(7.0), "b": np.eye(3)}
    npz = save_npz(tmp_path / "t.npz", **arrays)
    with np.load(npz) as got:
        assert set(got.files) == {"a", "b"} and all(np.array_equal(got[k], v) for k, v in arrays.items())
    before = png.read_bytes()
    with pytest.raises(OSError) as failed:
        with file_size_limit(len(before) // 2):
            save_figure(fig, png, dpi=60)
    plt.close(fig)
    assert failed.value.filename == str(png) and png.read_bytes() == before
    assert _names(tmp_path) == ["plot.png", "t.npz"]


def test_a_storage_error_is_one_line_and_exit_2_and_a_bug_stays_a_traceback(capsys):
    @report_user_errors("cnsdata")
    def full():
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/data/run/checkpoints/step-00000004")

    assert full() == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("cnsdata: error: /data/run/checkpoints/step-00000004: No space left")

    @report_user_errors("cnsdata")
    def forbidden():
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/data/ro/dataset.json")

    assert forbidden() == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["cnsdata: error: /data/ro/dataset.json: Permission denied (check the path and its permissions)"]

    @report_user_errors("cnsdata")
    def bug():
        raise OSError(errno.EBADF, os.strerror(errno.EBADF))

    with pytest.raises(OSError):
        bug()
