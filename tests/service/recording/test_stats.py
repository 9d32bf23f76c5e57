import numpy as np
import pytest

from service.recording.stats import timing_stats


def test_timing_stats_are_the_median_p99_and_max_of_the_samples():
    samples = np.arange(1, 101, dtype=float)  # 1 .. 100 us
    assert timing_stats(samples) == {"median_us": 50.5, "p99_us": pytest.approx(99.01), "max_us": 100.0}


def test_timing_stats_scale_and_prefix():
    assert timing_stats([2000.0, 4000.0], prefix="encode_", scale=1e-3) == {
        "encode_median_us": 3.0, "encode_p99_us": pytest.approx(3.98), "encode_max_us": 4.0}


def test_timing_stats_refuse_no_samples():
    with pytest.raises(ValueError, match="at least one sample"):
        timing_stats([])
