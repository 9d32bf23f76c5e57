"""A stream's sequence window: no message moves it further than its rule allows."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.wire.admission import AHEAD, AHEAD_TICKS, BEHIND_TICKS, OLD, SequenceWindow

U64 = st.integers(min_value=0, max_value=2**64 - 1)


def test_the_first_message_must_be_near_tick_zero():
    window = SequenceWindow()
    assert window.refusal(0) is None
    assert window.refusal(AHEAD_TICKS) is None
    assert window.refusal(AHEAD_TICKS + 1) == AHEAD
    assert window.refusal(2**64 - 1) == AHEAD


def test_a_taken_message_moves_the_window_by_itself_only():
    window = SequenceWindow()
    window.take(10)
    assert window.refusal(10) == OLD  # a replay
    assert window.refusal(9) == OLD
    assert window.refusal(11) is None
    assert window.refusal(10 + AHEAD_TICKS) is None
    assert window.refusal(11 + AHEAD_TICKS) == AHEAD


def test_an_own_tick_bounds_the_answers_both_ways():
    window = SequenceWindow()
    window.take(95)
    assert window.refusal(101, own_tick=100) == AHEAD  # an answer to a frame not sent yet
    assert window.refusal(100, own_tick=100) is None
    assert window.refusal(96, own_tick=100) is None
    assert window.refusal(95, own_tick=100) == OLD
    fresh = SequenceWindow()
    assert fresh.refusal(100 - BEHIND_TICKS - 1, own_tick=100) == OLD  # too late to apply
    assert fresh.refusal(100 - BEHIND_TICKS, own_tick=100) is None
    assert fresh.refusal(0, own_tick=100, behind=0) == OLD


def test_on_a_wall_clock_the_window_moves_on_with_time():
    now = [0.0]
    window = SequenceWindow(period=0.001, clock=lambda: now[0])
    window.take(1000)
    assert window.refusal(1000 + AHEAD_TICKS + 500) == AHEAD
    now[0] += 0.5  # a 0.5 s stall: the sender's clock went on
    assert window.refusal(1000 + AHEAD_TICKS + 500) is None
    assert window.refusal(1000 + AHEAD_TICKS + 501) == AHEAD


@given(st.lists(U64, max_size=60), st.integers(min_value=0, max_value=10**6))
def test_no_sequence_of_messages_jumps_further_than_the_window(sequences, start):
    """Whatever a sender sends, each message taken is at most AHEAD_TICKS past the one before (tick 0 first)."""
    window = SequenceWindow()
    window.take(start)
    before = start
    for sequence in sequences:
        if window.refusal(sequence) is None:
            assert before < sequence <= before + AHEAD_TICKS
            window.take(sequence)
            before = sequence
        else:
            assert window.newest == before


@given(U64, st.integers(min_value=0, max_value=2**40))
def test_an_answer_is_never_ahead_of_the_receivers_own_tick(sequence, own_tick):
    window = SequenceWindow()
    if window.refusal(sequence, own_tick=own_tick) is None:
        assert own_tick - BEHIND_TICKS <= sequence <= own_tick


@pytest.mark.parametrize("ahead, period", [(0, None), (4, 0.0), (4, -1.0)])
def test_a_window_with_no_room_is_refused(ahead, period):
    with pytest.raises(ValueError):
        SequenceWindow(ahead=ahead, period=period)
