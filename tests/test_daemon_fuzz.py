"""bench/fuzz_daemon.py in a short form: random request lines of every kind from
several clients at once, against the real daemon, while a subscriber counts
predictions. Bounded by a number of lines (a few seconds of work); the script's long
run (``--minutes 10``) is the one reported in closing notes."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from runtime_bundles import write_bundle

from tactedge.bench import fuzz_daemon as fuzz


@pytest.mark.slow
def test_every_line_gets_one_reply_in_order_and_the_daemon_misses_nothing(
        tmp_path: Path) -> None:
    model = write_bundle(tmp_path / "tiny.onnx")
    fig = fuzz.run(tmp_path / "work", rounds=2, clients=4, lines=150, seed=1, model=model,
                   source="sim://?material=1&seed=3", stride=25)
    assert fig.daemon_exits == 0 and fig.failures == [], fig.failures
    assert fig.requests == 2 * 4 * 150 and fig.replies == fig.requests
    assert fig.lost == 0 and fig.misordered == 0
    assert fig.predictions > 0 and fig.missed_predictions == 0
    assert fig.clients_left == 0


def test_the_generator_makes_every_kind_of_line() -> None:
    rng = random.Random(0)
    lines = [fuzz.make_line(rng, i, ["good.onnx"]) for i in range(3000)]
    data = [line for line, _ in lines]
    assert sum(expect is not None for _, expect in lines) > 1000  # most carry an id
    assert any(len(x) > fuzz.MAX_LINE for x in data)  # over-long
    assert any(b"\\ud800" in x for x in data)  # lone surrogates, escaped
    bad_utf8 = 0
    for x in data:
        try:
            x.decode("utf-8")
        except UnicodeDecodeError:
            bad_utf8 += 1
    assert bad_utf8 > 10
    for kind in (b"status", b"reload", b"subscribe"):
        assert any(x.startswith(kind) for x in data)  # the shell form
        assert any(b'"request": "' + kind + b'"' in x for x in data)
