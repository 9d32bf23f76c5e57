"""The record written as it goes: rows read back as written, a file cut anywhere readable to its last block."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from service.recording.row_file import RecordError, RowFile, read_rows

COLUMNS = [("tick", ()), ("phase", ()), ("pose", (4, 4)), ("wrench", (6,))]


def _write(path, rows: int, **options) -> list[tuple]:
    rng = np.random.default_rng(7)
    written = []
    f = RowFile(path, COLUMNS, text=("phase",), **options)
    for tick in range(rows):
        values = (tick, ("move", "hold", "stopped")[tick % 3], rng.normal(size=(4, 4)), rng.normal(size=6))
        f.append(*values)
        written.append(values)
    f.close()
    return written


def test_rows_read_back_as_written(tmp_path):
    written = _write(tmp_path / "r.mcap", 1000, block_rows=64)
    record = read_rows(tmp_path / "r.mcap")
    assert record.complete and record.rows == 1000 and record.blocks == -(-1000 // 64)
    assert record.columns["tick"].tolist() == list(range(1000))
    assert record.columns["phase"].tolist() == [w[1] for w in written]
    np.testing.assert_array_equal(record.columns["pose"], np.array([w[2] for w in written]))
    assert record.columns["wrench"].shape == (1000, 6)


def test_a_block_is_written_once_it_is_old(tmp_path):
    f = RowFile(tmp_path / "r.mcap", COLUMNS, text=("phase",), block_rows=1000, flush_s=0.05)
    f.append(0, "move", np.eye(4), np.zeros(6))
    time.sleep(0.06)
    f.flush_if_due()
    deadline = time.monotonic() + 2.0
    while (rows := read_rows(tmp_path / "r.mcap").rows) == 0 and time.monotonic() < deadline:
        time.sleep(0.01)  # the writer thread's
    assert rows == 1
    f.close()


def test_a_row_of_the_wrong_size_is_refused_by_its_column(tmp_path):
    f = RowFile(tmp_path / "r.mcap", COLUMNS, text=("phase",))
    with pytest.raises(ValueError):
        f.append(0, "move", np.eye(3), np.zeros(6))
    with pytest.raises(ValueError):
        f.append(0, "move", np.eye(4))
    f.close()


def test_a_file_that_is_not_a_record_is_refused(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"not mcap at all")
    with pytest.raises(RecordError):
        read_rows(tmp_path / "x.mcap")
    with pytest.raises(RecordError):
        read_rows(tmp_path / "missing.mcap")


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9, 0.999])
def test_a_file_cut_short_reads_to_its_last_whole_block(tmp_path, keep):
    _write(tmp_path / "r.mcap", 2000, block_rows=100)
    data = (tmp_path / "r.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * keep)])
    record = read_rows(tmp_path / "cut.mcap")
    assert not record.complete and record.ended
    assert record.rows % 100 == 0 and 0 < record.rows <= 2000
    assert keep > 0.95 or record.rows < 2000  # (the last 0.1 % is the summary and footer)
    assert record.columns["tick"].tolist() == list(range(record.rows))


WRITER = """
import sys, time, numpy as np
from pathlib import Path
from service.recording.row_file import RowFile
f = RowFile(Path(sys.argv[1]), [("tick", ()), ("wrench", (6,))], block_rows=10_000, flush_s=0.2)
tick = 0
while True:
    f.append(tick, np.full(6, tick))
    tick += 1
    if tick == 500:
        print("written", flush=True)
    time.sleep(0.001)
"""


def test_a_file_with_no_block_yet_is_an_empty_record(tmp_path):
    f = RowFile(tmp_path / "r.mcap", COLUMNS, text=("phase",))
    f.append(0, "move", np.eye(4), np.zeros(6))
    record = read_rows(tmp_path / "r.mcap")  # (the block is still waiting in memory)
    assert record.rows == 0 and not record.complete and record.ended
    f.close()
    assert read_rows(tmp_path / "r.mcap").rows == 1


def test_a_killed_writer_loses_at_most_its_last_block(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=os.getcwd())
    try:
        assert proc.stdout.readline().strip() == "written"
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    record = read_rows(path)
    assert not record.complete
    assert record.rows >= 500  # everything older than flush_s (0.2 s) was on disk
    assert record.columns["tick"].tolist() == list(range(record.rows))
    np.testing.assert_array_equal(record.columns["wrench"][:, 3], np.arange(record.rows))
