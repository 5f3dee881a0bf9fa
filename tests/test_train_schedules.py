"""Schedules are pure functions that refuse nonsense."""

from __future__ import annotations

import math

import pytest

from tactedge.train.schedules import cosine_schedule, warmup_cosine


def test_cosine_schedule_runs_from_start_to_end() -> None:
    values = [cosine_schedule(s, 11, 0.996, 1.0) for s in range(11)]
    assert values[0] == pytest.approx(0.996) and values[-1] == pytest.approx(1.0)
    assert values[5] == pytest.approx(0.998)
    assert all(a <= b for a, b in zip(values, values[1:], strict=False))
    assert cosine_schedule(0, 1, 0.5, 2.0) == 2.0
    down = [cosine_schedule(s, 5, 1.0, 0.0) for s in range(5)]
    assert down == sorted(down, reverse=True)


@pytest.mark.parametrize(
    ("step", "max_steps", "start", "end"),
    [(5, 5, 0.0, 1.0), (-1, 5, 0.0, 1.0), (0, 0, 0.0, 1.0), (0, 5, math.nan, 1.0),
     (0, 5, 0.0, math.inf)],
)
def test_cosine_schedule_refuses_nonsense(step: int, max_steps: int, start: float,
                                          end: float) -> None:
    with pytest.raises(ValueError):
        cosine_schedule(step, max_steps, start, end)


def test_warmup_cosine() -> None:
    lrs = [warmup_cosine(s, 20, 1e-3, 4) for s in range(20)]
    assert lrs[0] == pytest.approx(2e-4) and max(lrs) == pytest.approx(1e-3)
    assert lrs[4] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(2e-5)
    with pytest.raises(ValueError):
        warmup_cosine(0, 10, 1e-3, 10)
    with pytest.raises(ValueError):
        warmup_cosine(0, 10, -1.0, 0)
