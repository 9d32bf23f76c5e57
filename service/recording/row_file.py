"""A process's per-tick record written as it goes: float64 rows in blocks, one MCAP message and one zstd chunk a
block, on disk within `flush_s`, so that a process killed at any moment leaves a file readable up to its last
block (a process's memory holds one block, however long the run).

A block's message is a small JSON header (rows, and the vocabulary of the text columns so far), then the rows,
C order, little-endian float64. Text columns (a phase, a solver status) are kept as codes into that vocabulary.
The channel's schema names the columns and their shapes. Blocks are handed to a writer thread: compressing and
writing (both release the GIL) stay off the caller's loop.
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

ENCODING = "tandem.rows/1"
"""The messages' and the schema's encoding: the header and rows described above."""
_HEADER_SIZE = struct.Struct("<I")


class RecordError(Exception):
    """A record file that cannot be read as rows (not an MCAP file, no schema, a column that does not fit)."""


class RowFile:
    """Rows of named columns appended one a tick, written in blocks by a thread.

    columns: (name, shape) in row order; a shape () is one float. text: the names among them that hold strs.
    block_rows / flush_s: a block is written when it has that many rows or its first row is that old [s].
    """

    def __init__(self, path: Path, columns: list[tuple[str, tuple[int, ...]]], text: tuple[str, ...] = (),
                 block_rows: int = 256, flush_s: float = 0.5, name: str = "rows"):
        self.shapes = {name_: tuple(shape) for name_, shape in columns}
        self.slices = _slices(self.shapes)
        self.width = max((s.stop for s in self.slices.values()), default=0)
        unknown = [t for t in text if t not in self.shapes or self.shapes[t] != ()]
        if unknown:
            raise ValueError(f"{name}: text columns must be one-float columns of the row, got {unknown}")
        self.text = tuple(text)
        self.codes: dict[str, dict[str, int]] = {t: {} for t in text}
        self._slices = tuple(self.slices.values())
        self._text_of = tuple(n if n in text else None for n in self.shapes)
        self._flatten = tuple(len(s) > 1 for s in self.shapes.values())
        self.block_rows, self.flush_s = int(block_rows), float(flush_s)
        self.rows_written = 0
        self._block = np.empty((self.block_rows, self.width))
        self._n, self._started = 0, 0.0
        self._file = open(path, "wb")  # flushed after each block: the kernel's as soon as written
        self._writer = Writer(self._file, chunk_size=1, compression=CompressionType.ZSTD)  # a chunk a block
        self._writer.start(profile="", library="tandem")
        schema = json.dumps({"columns": [[n, list(s)] for n, s in self.shapes.items()], "text": list(text),
                             "dtype": "<f8"}).encode()
        schema_id = self._writer.register_schema(name, ENCODING, schema)
        self._channel = self._writer.register_channel(name, ENCODING, schema_id)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._failure: BaseException | None = None
        self._thread = threading.Thread(target=self._write_blocks, name=f"{name}-writer", daemon=True)
        self._thread.start()

    def append(self, *values) -> None:
        """One row: a value per column, in order (arrays of the column's shape, floats, strs for text columns)."""
        if self._n == 0:
            self._started = time.monotonic()
        row = self._block[self._n]
        for where, text, flat, value in zip(self._slices, self._text_of, self._flatten, values, strict=True):
            if text is not None:
                value = self._code(text, value)
            row[where] = value.ravel() if flat else value
        self._n += 1
        if self._n == self.block_rows or time.monotonic() - self._started >= self.flush_s:
            self.flush()

    def flush_if_due(self) -> None:
        """Write the rows waiting if the oldest is `flush_s` old: for a loop that may stop adding rows."""
        if self._n and time.monotonic() - self._started >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Hand the rows waiting to the writer thread (RecordError if it failed on an earlier block)."""
        if self._failure is not None:
            raise RecordError(f"writing the record failed: {self._failure}") from self._failure
        if self._n:
            header = json.dumps({"rows": self._n, "codes": {t: list(c) for t, c in self.codes.items()}}).encode()
            self._queue.put((header, self._block[: self._n].copy(), self.rows_written))
            self.rows_written += self._n
            self._n = 0

    def close(self) -> None:
        """Write what is left, the file's summary and footer; join the writer thread."""
        self.flush()
        self._queue.put(None)
        self._thread.join()
        try:
            if self._failure is None:
                self._writer.finish()
        finally:
            self._file.close()
        if self._failure is not None:
            raise RecordError(f"writing the record failed: {self._failure}") from self._failure

    def _code(self, column: str, text: str) -> int:
        codes = self.codes[column]
        code = codes.get(text)
        if code is None:
            code = codes[text] = len(codes)
        return code

    def _write_blocks(self) -> None:
        while (item := self._queue.get()) is not None:
            header, rows, first = item
            if self._failure is not None:
                continue
            try:
                stamp = time.time_ns()
                data = _HEADER_SIZE.pack(len(header)) + header + rows.astype("<f8", copy=False).tobytes()
                self._writer.add_message(self._channel, log_time=stamp, publish_time=stamp, sequence=first,
                                         data=data)
                self._file.flush()
            except BaseException as failure:  # kept for the caller's next flush: a thread cannot raise to it
                self._failure = failure


@dataclass
class RowRecord:
    """What a record file holds: its columns (first axis: row), whether it ended cleanly, and if not why."""

    columns: dict[str, np.ndarray] = field(default_factory=dict)
    complete: bool = False
    rows: int = 0
    blocks: int = 0
    ended: str = ""  # how the readable part ended, if not with the footer

    def report(self) -> dict:
        return {"rows": self.rows, "blocks": self.blocks, "complete": self.complete, "ended": self.ended}


def read_rows(path: Path) -> RowRecord:
    """The rows of a RowFile, up to its last whole block (a file cut short by a killed writer reads as far as it
    goes: complete False, and `ended` says where it stopped). RecordError if it is not such a file."""
    record = RowRecord()
    columns: list[tuple[str, tuple[int, ...]]] | None = None
    text: list[str] = []
    blocks: list[tuple[dict, np.ndarray]] = []
    try:
        with open(path, "rb") as f:
            for item in StreamReader(f, validate_crcs=True).records:
                if isinstance(item, Schema):
                    if item.encoding != ENCODING:
                        raise RecordError(f"{path}: schema {item.name!r} is {item.encoding!r}, not {ENCODING}")
                    described = json.loads(item.data)
                    columns = [(str(n), tuple(int(v) for v in s)) for n, s in described["columns"]]
                    text = [str(t) for t in described.get("text", [])]
                elif isinstance(item, Message):
                    blocks.append(_block(path, item.data, columns))
                elif isinstance(item, Footer):
                    record.complete = True
    except EndOfFile as cut:  # the file stops within a record: a writer killed mid-block, or before any block
        if columns is None:
            record.ended = "no block was written"
            return record
        record.ended = f"cut within a record after {len(blocks)} blocks ({cut!r})"
    except (McapError, struct.error, ValueError, KeyError, TypeError, OSError) as bad:
        if columns is None or isinstance(bad, (FileNotFoundError, IsADirectoryError)):
            raise RecordError(f"{path}: not a readable record ({type(bad).__name__}: {bad})") from bad
        record.ended = f"unreadable after {len(blocks)} blocks ({type(bad).__name__}: {bad})"
    if columns is None:
        raise RecordError(f"{path}: no schema (a foreign file)")
    slices = _slices(dict(columns))
    width = max((s.stop for s in slices.values()), default=0)
    rows = np.concatenate([b for _, b in blocks]) if blocks else np.zeros((0, width))
    codes = blocks[-1][0].get("codes", {}) if blocks else {}
    for name, shape in columns:
        values = rows[:, slices[name]].reshape(-1, *shape)
        if name in text:
            vocabulary = np.array(codes.get(name, []) + ["?"], dtype=object)
            values = vocabulary[np.clip(values.astype(int), 0, len(vocabulary) - 1)].astype(str)
        record.columns[name] = values
    record.rows, record.blocks = len(rows), len(blocks)
    if not record.complete and not record.ended:
        record.ended = "no footer: the writer stopped before closing the file"
    return record


def _slices(shapes: dict[str, tuple[int, ...]]) -> dict[str, slice]:
    """Each column's floats in a row, columns end to end in order."""
    slices, at = {}, 0
    for name, shape in shapes.items():
        size = int(np.prod(shape, dtype=int))
        slices[name], at = slice(at, at + size), at + size
    return slices


def _block(path: Path, data: bytes, columns) -> tuple[dict, np.ndarray]:
    if columns is None:
        raise RecordError(f"{path}: a block before the schema")
    (size,) = _HEADER_SIZE.unpack_from(data)
    header = json.loads(data[_HEADER_SIZE.size : _HEADER_SIZE.size + size])
    width = sum(int(np.prod(s, dtype=int)) for _, s in columns)
    rows = np.frombuffer(data, dtype="<f8", offset=_HEADER_SIZE.size + size)
    if rows.size != int(header["rows"]) * width:
        raise RecordError(f"{path}: a block of {rows.size} floats, not {header['rows']} rows of {width}")
    return header, rows.reshape(-1, width)
