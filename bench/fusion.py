"""``tactedge bench fusion [--json]``: single windows against fused decisions.

The simulated skin sweeps one material after another (``--sweeps`` sweeps each,
every material of the labelled world in a seeded random order, one day of one
skin per seed), through the whole robot road: firmware bytes → decoder → C
windower (stride ``--stride``) → contact gate → the model. The classified
windows' predictions are computed once; each :class:`DecisionFusion` size
``N`` is then run over that same sequence, so every ``N`` is scored on exactly
the same windows. A decision is correct when it names the material the skin
touched at the window's last frame.

Two fusions are reported side by side:

* ``episode`` — what the runtime and the daemon do (``--fuse N``): the last
  ``N`` windows of one contact episode; the first ``N − 1`` decisions of an
  episode hold fewer windows (``accuracy_full`` scores only those with all N);
* ``sweeps`` — TacNet-II's setting, for comparison: one window per sweep (the
  middle classified window of its episode), fused over the last ``N`` sweeps
  of the same material, scored once ``N`` such sweeps are in. It needs to know
  the material did not change between the sweeps, which a robot in service
  does not, so it is a reference only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data.materials import labelled_bank
from tactedge.data.synth import SweepStream
from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry
from tactedge.machine import cpu_label
from tactedge.runtime.bundle import default_model_path
from tactedge.runtime.classifier import Classifier, Prediction
from tactedge.runtime.fusion import DecisionFusion
from tactedge.sources.sim import SimSource

__all__ = ["FUSE_N", "MaterialTour", "measure", "run"]

FUSE_N = (1, 2, 3, 5, 10)


class MaterialTour(SweepStream):
    """A :class:`SweepStream` whose material changes every ``sweeps`` sweeps, in the
    order ``materials``, round and round; ``ends``/``materials_at`` record each sweep's
    end frame (exclusive) and material, so any frame index can be labelled."""

    def __init__(self, materials: list[int], sweeps: int, seed: int = 0,
                 geometry: SensorGeometry | None = None) -> None:
        if not materials or sweeps < 1:
            raise ConfigError("a material tour needs materials and >= 1 sweep each")
        super().__init__(materials[0], seed, geometry)
        self.order = list(materials)
        self.every = sweeps
        self.ends: list[int] = []
        self.materials_at: list[int] = []

    def _next_sweep(self) -> npt.NDArray[Any]:
        i = self.sweeps // self.every
        self.material = self.order[i % len(self.order)]
        frames = super()._next_sweep()
        self.ends.append((self.ends[-1] if self.ends else 0) + int(frames.shape[0]))
        self.materials_at.append(self.material)
        return frames

    def sweep_of(self, frame: int) -> int:
        """Index of the sweep that frame ``frame`` (0-based) belongs to."""
        return bisect_right(self.ends, frame)


@dataclass
class _Run:
    preds: list[Prediction] = field(default_factory=list)  # every window, idle ones too
    truth: list[int] = field(default_factory=list)  # material of each window's last frame
    sweep: list[int] = field(default_factory=list)
    frames: int = 0
    windows: int = 0
    no_contact: int = 0


def _collect(clf: Any, seed: int, sweeps: int, stride: int, materials: int) -> _Run:
    order = [int(m) for m in np.random.default_rng([seed, 0xF05E]).permutation(materials)]
    tour = MaterialTour(order, sweeps, seed, clf.metadata.geometry)
    total = sweeps * materials
    out = _Run()
    with SimSource(seed=seed, geometry=clf.metadata.geometry, speed=None,
                   generator=tour.read) as skin:
        stream = clf.stream(skin, stride, emit_no_contact=True)
        for pred in stream:
            # seq == frame index: a fault-free skin from its first boot
            s = tour.sweep_of(pred.seq_end)
            if s >= total:
                break
            out.preds.append(pred)
            out.truth.append(tour.materials_at[s])
            out.sweep.append(s)
        out.frames, out.windows = stream.stats.frames, stream.stats.windows
        out.no_contact = stream.stats.no_contact
    return out


def _score_episode(runs: list[_Run], n: int, stride: int, names: tuple[str, ...],
                   sim_names: list[str]) -> dict[str, Any]:
    correct = full = full_correct = decisions = 0
    for r in runs:
        fusion = DecisionFusion(n, stride, names)
        for pred, truth in zip(r.preds, r.truth, strict=True):
            out = fusion.update(pred)
            if out.label is None:
                continue
            decisions += 1
            ok = out.label == sim_names[truth]
            correct += ok
            if fusion.fused == n:
                full += 1
                full_correct += ok
    return {"n": n, "decisions": decisions, "accuracy": correct / max(decisions, 1),
            "full": full, "accuracy_full": full_correct / full if full else None}


def _score_sweeps(runs: list[_Run], n: int, sim_names: list[str],
                  names: tuple[str, ...]) -> dict[str, Any]:
    """TacNet-II's fusion: one window per sweep, the last n sweeps of one material."""
    correct = total = 0
    for r in runs:
        per_sweep: dict[int, list[int]] = {}
        for i, (p, s) in enumerate(zip(r.preds, r.sweep, strict=True)):
            if p.label is not None:
                per_sweep.setdefault(s, []).append(i)
        history: list[npt.NDArray[np.float64]] = []
        last_material = -1
        for s in sorted(per_sweep):
            idx = per_sweep[s]
            i = idx[len(idx) // 2]
            truth = r.truth[i]
            if truth != last_material:
                history, last_material = [], truth
            history.append(np.log(np.maximum(r.preds[i].probabilities.astype(np.float64),
                                              1e-38)))
            if len(history) < n:
                continue  # scored only once n sweeps of this material are in
            fused = np.mean(history[-n:], axis=0)
            total += 1
            correct += names[int(np.argmax(fused))] == sim_names[truth]
    return {"n": n, "decisions": total, "accuracy": correct / total if total else None}


def _agreement(runs: list[_Run]) -> float:
    """How often two consecutive windows of one episode pick the same class: the
    windows overlap by 1 − stride / L, so they are far from independent votes."""
    same = pairs = 0
    for r in runs:
        for a, b in zip(r.preds, r.preds[1:], strict=False):
            if a.label is not None and b.label is not None and b.seq_end - a.seq_end > 0:
                pairs += 1
                same += a.index == b.index
    return same / pairs if pairs else 0.0


def measure(model: str | None = None, seeds: int = 2, sweeps: int = 10, stride: int = 75,
            materials: int | None = None, fuse: tuple[int, ...] = FUSE_N) -> dict[str, Any]:
    if seeds < 1 or sweeps < 1 or stride < 1:
        raise ConfigError("bench fusion needs --seeds, --sweeps and --stride >= 1")
    path = str(model if model is not None else default_model_path())
    clf = Classifier.load(path)
    names = clf.class_names
    k = len(names) if materials is None else materials
    if not 1 <= k <= 36:
        raise ConfigError(f"--materials must be within 1..36, got {k}")
    sim_names = [m.name for m in labelled_bank(36)]
    t0 = time.perf_counter()
    runs = [_collect(clf, seed, sweeps, stride, k) for seed in range(seeds)]
    wall = time.perf_counter() - t0
    classified = [p for r in runs for p in r.preds if p.label is not None]
    episodes = [_score_episode(runs, n, stride, names, sim_names) for n in fuse]
    lengths = []
    for r in runs:
        fusion = DecisionFusion(10**6, stride, names)
        run_len = 0
        for p in r.preds:
            fusion.update(p)
            if fusion.fused == 0 and run_len:
                lengths.append(run_len)
            run_len = fusion.fused
        if run_len:
            lengths.append(run_len)
    return {
        "model": path,
        "cpu": cpu_label(),
        "seeds": seeds,
        "materials": k,
        "sweeps_per_material": sweeps,
        "stride": stride,
        "window": clf.metadata.window.length,
        "frames": sum(r.frames for r in runs),
        "windows": sum(r.windows for r in runs),
        "no_contact": sum(r.no_contact for r in runs),
        "classified": len(classified),
        "episodes": len(lengths),
        "windows_per_episode_mean": float(np.mean(lengths)) if lengths else 0.0,
        "adjacent_agreement": _agreement(runs),
        # every seed streams a day of the skin of its own, none the model trained on
        "accuracy_kind": "new-day",
        "episode": episodes,
        "sweeps": [_score_sweeps(runs, n, sim_names, names) for n in fuse],
        "wall_s": round(wall, 2),
    }


def _table(doc: dict[str, Any]) -> str:
    lines = [
        f"bench fusion: {doc['materials']} materials × {doc['sweeps_per_material']} sweeps, "
        f"{doc['seeds']} seed(s), window {doc['window']} stride {doc['stride']}, "
        f"{doc['classified']} classified windows in {doc['episodes']} contact episodes "
        f"(mean {doc['windows_per_episode_mean']:.1f} windows each); consecutive windows "
        f"agree {100 * doc['adjacent_agreement']:.1f} % of the time; {doc['cpu']}",
        "new-day accuracy (each seed streams a day of the skin the model never saw):",
        "   N  episode fusion: accuracy (decisions)  all-N only (decisions)  |  "
        "N sweeps of one material: accuracy (decisions)",
    ]
    for e, s in zip(doc["episode"], doc["sweeps"], strict=True):
        full = "n/a" if e["accuracy_full"] is None else f"{100 * e['accuracy_full']:5.1f} %"
        sweep = "n/a" if s["accuracy"] is None else f"{100 * s['accuracy']:5.1f} %"
        lines.append(
            f"  {e['n']:2d}  {100 * e['accuracy']:5.1f} % ({e['decisions']:5d})"
            f"                {full:>7} ({e['full']:5d})       |  {sweep:>7} ({s['decisions']})"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    sweeps = args.sweeps if args.sweeps is not None else 10
    doc = measure(args.model, seeds=args.seeds, sweeps=sweeps, stride=args.stride,
                  materials=args.materials)
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
    else:
        print(_table(doc))
    return 0
