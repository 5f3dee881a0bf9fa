"""``tactedge bench preprocess`` runs end to end and reports both backends."""

from __future__ import annotations

import argparse
import json

from tactedge import preprocess as pp
from tactedge.bench import preprocess as bench


def test_bench_preprocess_json(capsys):
    rc = bench.run(argparse.Namespace(json=True, repeats=1))
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["backend"] == pp.BACKEND
    w = doc["window"]
    assert (w["length"], w["taxels"]) == (1000, 16)
    backends = {"c", "numpy"} if pp.BACKEND == "c" else {"numpy"}
    for mode in ("emit", "fixed", "zscore"):
        assert backends <= set(w[mode])
        assert all(w[mode][b]["us_per_window"] > 0 for b in backends)
    assert w["memcpy"]["us_per_window"] > 0
    runs = doc["stream"]["runs"]
    assert {(r["stride"], r["chunk"]) for r in runs} == {
        (s, c) for s in (250, 1) for c in (1, 8, 64)
    }


def test_bench_preprocess_table(capsys):
    assert bench.run(argparse.Namespace(json=False, repeats=1)) == 0
    out = capsys.readouterr().out
    assert "memcpy" in out and "zscore" in out and "numpy/C" in out
