"""Summaries of timing samples: the median, p99 and max that every benchmark and report gives."""

from __future__ import annotations

import numpy as np


def timing_stats(samples_us, prefix: str = "", scale: float = 1.0) -> dict[str, float]:
    """{prefix}median_us, {prefix}p99_us and {prefix}max_us of samples (times scale, e.g. 1e-3 for ns) [us].

    Refuses an empty sample: a timing summary of nothing is a bug in the caller, not a zero.
    """
    a = np.asarray(samples_us, dtype=float) * scale
    if a.size == 0:
        raise ValueError("timing_stats needs at least one sample")
    return {f"{prefix}median_us": float(np.median(a)), f"{prefix}p99_us": float(np.percentile(a, 99)),
            f"{prefix}max_us": float(a.max())}
