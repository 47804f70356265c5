"""The run's metrics log read while it is written, and cut back after a kill mid-row."""

import json

from cnstrain.train import read_metrics
from cnstrain.train.runlog import RunLog


def _rows(n):
    return [{"step": s, "loss": 1.0 / s} for s in range(1, n + 1)]


def test_a_row_not_yet_written_whole_is_not_read(tmp_path):
    log = RunLog(tmp_path, start_step=0, enabled=True)
    for r in _rows(3):
        log.write(r)
    log.close()
    whole = (tmp_path / "metrics.jsonl").read_text()
    assert read_metrics(tmp_path) == _rows(3)
    row4 = json.dumps({"step": 4, "loss": 0.25}, sort_keys=True) + "\n"
    # every point a reader can find the fourth row at while the writer appends it
    for cut in range(len(row4)):
        (tmp_path / "metrics.jsonl").write_text(whole + row4[:cut])
        assert read_metrics(tmp_path) == _rows(3), cut
    (tmp_path / "metrics.jsonl").write_text(whole + row4)
    assert read_metrics(tmp_path) == _rows(4)


def test_a_resume_after_a_kill_mid_row_keeps_the_whole_rows_up_to_its_step(tmp_path):
    log = RunLog(tmp_path, start_step=0, enabled=True)
    for r in _rows(5):
        log.write(r)
    log.close()
    path = tmp_path / "metrics.jsonl"
    path.write_text(path.read_text() + '{"loss": 0.16, "st')  # killed while writing step 6
    log = RunLog(tmp_path, start_step=4, enabled=True)
    assert read_metrics(tmp_path) == _rows(4)
    log.write({"step": 5, "loss": 0.5})
    log.close()
    assert read_metrics(tmp_path) == _rows(4) + [{"step": 5, "loss": 0.5}]
    assert path.read_text().endswith("\n")
