"""A batched call's progress bar (issue 42, point 7): the panel runs each method's episodes in
one call, so its bar shows the time so far and the default set's estimate instead of 0/N."""

from __future__ import annotations

import io
import time

from tqdm import tqdm

from dpt_jax.transfer import episode_runs
from dpt_jax.transfer.progress import null_progress


class _Bar:
    disable = False

    def __init__(self) -> None:
        self.notes: list[str] = []

    def set_postfix_str(self, s: str) -> None:
        self.notes.append(s)


def test_clock_text_gives_the_estimate_and_says_when_it_is_past():
    assert episode_runs.clock_text(37.4, (6.0, 20)) == (
        "one batched call, 37 s so far (of ~120 s at the default set's 6 s per episode)")
    assert episode_runs.clock_text(130, (6.0, 20)).endswith(
        "(past ~120 s at the default set's 6 s per episode)")
    assert episode_runs.clock_text(3, None) == "one batched call, 3 s so far"


def test_the_bar_ticks_while_the_call_runs_and_the_result_passes_through():
    bar = _Bar()
    out = episode_runs.with_clock(bar, (5.0, 2), lambda: time.sleep(0.45) or 7, every_s=0.1)
    assert out == 7
    assert bar.notes[0] == episode_runs.clock_text(0.0, (5.0, 2))
    assert len(bar.notes) >= 4  # the first, at least two beats, the last
    assert all(n.startswith("one batched call, 0 s so far (of ~10 s at the default set's 5 s")
               for n in bar.notes)


def test_a_real_tqdm_bar_shows_the_note_and_a_hidden_one_is_left_alone():
    sink = io.StringIO()
    bar = tqdm(total=4, desc="test phase, HiP-MDP", file=sink, mininterval=0)
    episode_runs.with_clock(bar, (1.0, 4), lambda: time.sleep(0.25), every_s=0.05)
    bar.update(4)
    bar.close()
    assert "one batched call" in sink.getvalue() and "of ~4 s" in sink.getvalue()
    hidden = tqdm(total=4, disable=True)
    assert episode_runs.with_clock(hidden, None, lambda: 3) == 3
    assert episode_runs.with_clock(null_progress(4, "x"), None, lambda: 5) == 5
