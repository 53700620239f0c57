"""The shared chunk loop's progress line: elapsed time, ETA and steps/s (the loop itself runs in every experiment
test, through experiments.maze and experiments.aircombat)."""

from __future__ import annotations

import pytest

from experiments.harness.chunk_loop import eta, format_seconds


@pytest.mark.parametrize(
    "seconds, text", [(0.4, "0 s"), (7.2, "7 s"), (59.6, "1m00s"), (185, "3m05s"), (3600, "1h00m"), (3725, "1h02m")]
)
def test_durations_print_short(seconds, text):
    assert format_seconds(seconds) == text


def test_eta_leaves_out_the_compiling_chunk_once_another_is_timed():
    assert eta([30.0], 4) == 120.0  # only the first chunk so far: it is all there is
    assert eta([30.0, 2.0, 4.0, 3.0], 10) == 30.0  # the median of the steady chunks
    assert eta([30.0, 2.0], 0) == 0.0
