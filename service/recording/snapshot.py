"""A process's report kept on disk as it runs: a JSON file rewritten at most every `every_s` and at exit, each
time whole (written beside, then renamed over), so a killed process leaves its report of at most that long ago."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


class JsonSnapshot:
    """The report at `path`: `due()` says when it is time to rewrite it, `write(report)` rewrites it."""

    def __init__(self, path: Path, every_s: float = 1.0):
        self.path, self.every_s = Path(path), float(every_s)
        self._next = 0.0

    def due(self) -> bool:
        return time.monotonic() >= self._next

    def write(self, report: dict, final: bool = False) -> None:
        """Rewrite the file with `report` and "final" (True: written at the process's clean end)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        part = self.path.with_name(self.path.name + ".part")
        part.write_text(json.dumps({**report, "final": final}))
        os.replace(part, self.path)
        self._next = time.monotonic() + self.every_s
