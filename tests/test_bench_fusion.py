from __future__ import annotations

import contextlib
import io
import json

import numpy as np

from tactedge.bench.fusion import MaterialTour, _collect, _score_episode, _score_sweeps
from tactedge.cli import main
from tactedge.data.materials import labelled_bank
from tactedge.runtime.bundle import default_model_path
from tactedge.runtime.classifier import Classifier


def test_material_tour_labels_every_frame() -> None:
    tour = MaterialTour([4, 9, 2], sweeps=2, seed=1)
    frames = tour.read(12000)
    assert frames.shape == (12000, 16)
    assert tour.materials_at[:6] == [4, 4, 9, 9, 2, 2]
    ends = tour.ends
    assert all(b > a for a, b in zip(ends, ends[1:], strict=False))
    assert tour.sweep_of(0) == 0 and tour.sweep_of(ends[0] - 1) == 0
    assert tour.sweep_of(ends[0]) == 1 and tour.sweep_of(ends[2]) == 3


def test_scores_on_a_short_tour() -> None:
    clf = Classifier.load(default_model_path())
    sim_names = [m.name for m in labelled_bank(36)]
    run = _collect(clf, seed=0, sweeps=2, stride=75, materials=3)
    classified = [(p, t) for p, t in zip(run.preds, run.truth, strict=True) if p.label]
    assert classified and run.no_contact > 0
    # N = 1 is the single-window accuracy, counted here independently
    single = np.mean([p.label == sim_names[t] for p, t in classified])
    one = _score_episode([run], 1, 75, clf.class_names, sim_names)
    assert one["decisions"] == len(classified) and one["accuracy"] == single
    three = _score_episode([run], 3, 75, clf.class_names, sim_names)
    assert three["decisions"] == len(classified) and three["full"] < len(classified)
    # one decision per sweep of the 6; fusing 2 sweeps scores only the second of each material
    sweeps1 = _score_sweeps([run], 1, sim_names, clf.class_names)
    sweeps2 = _score_sweeps([run], 2, sim_names, clf.class_names)
    assert sweeps1["decisions"] == 6 and sweeps2["decisions"] == 3


def test_cli_json() -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", "fusion", "--json", "--seeds", "1", "--sweeps", "1",
                   "--materials", "2"])
    assert rc == 0
    doc = json.loads(out.getvalue())
    assert [e["n"] for e in doc["episode"]] == [1, 2, 3, 5, 10]
    assert doc["classified"] == doc["episode"][0]["decisions"] > 0
    assert doc["windows"] >= doc["classified"] + doc["no_contact"]
    assert doc["episodes"] >= 1 and 0.0 <= doc["adjacent_agreement"] <= 1.0
