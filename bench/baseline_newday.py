"""New-day accuracy with the runtime's baseline tracking, on recordings with their idle time.

    python -m tactedge.bench.baseline_newday [--model tactedge/models/default.onnx]
        [--seeds 12 13 14] [--per-class 10] [--lead-s 0 30] [--json]

A dataset of ``tactedge data synth`` holds the middle of each sweep only: no frame out
of contact, so nothing for a tracker to follow. On the robot the same touches come with
the skin idle around them. For each seed this script repeats ``synthesize``'s draws
(``synth._campaign``), renders every sweep whole (onset, sliding, release) and lays the
recording out as the robot lives it: ``--lead-s`` seconds of untouched skin after power
on, then sweep after sweep in the dataset's order, each after an idle gap of 0.2–0.8 s
(as ``sim://``), all on the recording's day. The runtime's tracker
(:func:`tactedge.runtime.baseline.track_frames`, reference = the training recording's
no-contact level, the bundle's gate) runs over that stream, and every dataset sample is
cut again from the tracked frames at its own place. Checked: the untracked cuts are the
dataset's samples, bit for bit. Scored with ``Classifier.predict`` on every window:
untracked, tracked, and the ceiling (the day's true offset removed exactly).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from tactedge.data import physics, synth
from tactedge.machine import cpu_label
from tactedge.runtime.baseline import BaselineTracking, track_frames
from tactedge.runtime.classifier import Classifier

DEFAULT_MODEL = "tactedge/models/default.onnx"
TRAIN: dict[str, Any] = {"materials": 36, "per_class": 100, "seed": 0}  # the shipped model's corpus


def recording(seed: int, per_class: int, lead_s: float, geometry: Any
              ) -> dict[str, Any]:
    """The stream of one recording: frames [n, T] uint8, each sample's first frame in it,
    the dataset samples [N, L, T] (for the check), labels, and the day offsets."""
    length = 1000
    c = synth._campaign(36, per_class, seed, geometry, length, "labelled", 0, synth.DAY_CHANGES)
    rate, taxels = geometry.rate_hz, geometry.taxels
    rng = np.random.default_rng([seed, 26])
    offset = c.skin.offset[None, :] + c.days["offset"][c.day_idx]  # [N, T] digits

    def idle(n: int, level: np.ndarray) -> np.ndarray:
        t = np.arange(n) / rate
        hum = 0.3 * np.sin(2 * np.pi * 50 * t + rng.uniform(0, 2 * np.pi))[:, None]
        x = level[None, :] + hum + 0.7 * rng.standard_normal((n, taxels))
        out: np.ndarray = np.clip(np.rint(x), 0, geometry.adc_max)
        return out.astype(np.uint8)

    start = (c.n_steps - length) // 2
    parts = [idle(int(lead_s * rate), offset[0])]
    at = parts[0].shape[0]
    starts = np.empty(c.mat_idx.size, np.int64)
    for lo in range(0, c.mat_idx.size, 48):
        hi = min(c.mat_idx.size, lo + 48)
        part = {k: v[lo:hi] for k, v in c.params.items()}
        digits = physics.render(part, c.bank, geometry, c.n_steps, c.skin, c.days, c.day_idx[lo:hi])
        sweeps = synth._quantize(digits, geometry)
        for j in range(hi - lo):
            gap = idle(int(rng.uniform(0.2, 0.8) * rate), offset[lo + j])
            parts += [gap, sweeps[j]]
            at += gap.shape[0]
            starts[lo + j] = at + start
            at += sweeps[j].shape[0]
    ds = synth.synthesize(36, per_class, seed, geometry)
    return {"frames": np.concatenate(parts), "starts": starts,
            "samples": ds.samples.reshape(len(ds), length, taxels), "labels": ds.labels,
            "day_offset": c.days["offset"][c.day_idx], "length": length}


def cut(frames: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    return np.stack([frames[s : s + length] for s in starts])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=DEFAULT_MODEL)
    ap.add_argument("--seeds", type=int, nargs="+", default=[12, 13, 14])
    ap.add_argument("--per-class", type=int, default=10)
    ap.add_argument("--lead-s", type=float, nargs="+", default=[0.0, 30.0])
    ap.add_argument("--hold-s", type=float, default=None, help="override the tracking's hold_s")
    ap.add_argument("--rate", type=float, default=None,
                    help="override the tracking's rate_digits_per_s")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    clf = Classifier.load(args.model)
    meta = clf.metadata
    gate = meta.contact_gate
    if gate is None:
        raise SystemExit("the model has no contact gate: baseline tracking needs one")
    g = meta.geometry
    tracking = meta.baseline_tracking or BaselineTracking.from_levels(
        synth.no_contact_level(geometry=g, **TRAIN),
        fit={"source": "synthetic skin: no-contact level of the training recording"})
    changes = {k: v for k, v in (("hold_s", args.hold_s), ("rate_digits_per_s", args.rate))
               if v is not None}
    tracking = BaselineTracking.from_dict({**tracking.to_dict(), **changes})
    rows = []
    for seed in args.seeds:
        for lead in args.lead_s:
            rec = recording(seed, args.per_class, lead, g)
            raw = cut(rec["frames"], rec["starts"], rec["length"])
            if not np.array_equal(raw, rec["samples"]):
                raise SystemExit(f"seed {seed}: the re-rendered sweeps are not the dataset's")
            tracked_frames = track_frames(rec["frames"], tracking, meta.normalization,
                                          gate.frame_threshold, g.rate_hz)
            tracked = cut(tracked_frames, rec["starts"], rec["length"])
            # the drift removed from each window (its first frame), against the day's truth
            drift = (raw[:, 0].astype(np.float32) - tracked[:, 0]).astype(np.float64)
            truth = rec["day_offset"] + (physics.Skin.make(g.taxels).offset
                                         - np.asarray(tracking.reference))
            ceiling = raw.astype(np.float32) - truth[:, None, :].astype(np.float32)
            y = rec["labels"]
            acc = {name: float((clf.predict(x)[0].argmax(1) == y).mean())
                   for name, x in (("untracked", raw), ("tracked", tracked),
                                   ("ceiling", ceiling))}
            err = np.abs(drift - truth)
            rows.append({"seed": seed, "lead_s": lead, **acc,
                         "residual_digits_median": float(np.median(err)),
                         "residual_digits_p90": float(np.quantile(err, 0.9)),
                         "windows": int(y.size)})
    doc = {"model": args.model, "cpu": cpu_label(), "tracking": tracking.to_dict(),
           "rows": rows}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    shown = {k: v for k, v in tracking.to_dict().items() if k not in ("reference", "fit")}
    print(f"model {args.model}; tracking {json.dumps(shown)}")
    print(f"{'seed':>4} {'lead s':>6} {'untracked':>9} {'tracked':>8} {'ceiling':>8} "
          f"{'residual median/p90 (digits)':>29}")
    for r in rows:
        print(f"{r['seed']:>4} {r['lead_s']:>6g} {r['untracked']:>9.1%} {r['tracked']:>8.1%} "
              f"{r['ceiling']:>8.1%} {r['residual_digits_median']:>14.2f} / "
              f"{r['residual_digits_p90']:.2f}")
    for lead in args.lead_s:
        sub = [r for r in rows if r["lead_s"] == lead]
        print(f"mean, lead {lead:g} s: untracked {np.mean([r['untracked'] for r in sub]):.1%}, "
              f"tracked {np.mean([r['tracked'] for r in sub]):.1%}, "
              f"ceiling {np.mean([r['ceiling'] for r in sub]):.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
