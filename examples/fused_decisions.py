"""Steadier decisions: fuse the last N windows of each contact episode.

    python examples/fused_decisions.py                          # simulated skin, material 3
    python examples/fused_decisions.py hid://1209:0001 --fuse 5 --model my.onnx

Each line shows the single window's label beside the fused one and how many windows
the fused decision holds; a line "no contact" ends an episode (the history is forgotten).
"""

from __future__ import annotations

import argparse
import itertools

import tactedge as te


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", nargs="?", default="sim://?material=3&seed=1&speed=1")
    parser.add_argument("--model", default=None, help="bundle (.onnx); default: the shipped one")
    parser.add_argument("--fuse", type=int, default=3, help="windows fused (default 3)")
    parser.add_argument("--stride", type=int, default=75, help="frames between windows")
    parser.add_argument("--count", type=int, default=40, help="stop after this many (0 = never)")
    args = parser.parse_args()

    clf = te.Classifier.load(args.model or te.default_model_path())
    fusion = te.DecisionFusion(args.fuse, args.stride, clf.class_names)
    with te.open_sensor(args.url) as skin:
        # emit_no_contact: the fusion must see contact end to start a new episode
        stream = clf.stream(skin, args.stride, emit_no_contact=True)
        try:
            for pred in itertools.islice(stream, args.count or None):
                fused = fusion.update(pred)
                if pred.label is None:
                    print(f"{pred.t_end / 1e6:8.3f} s  no contact")
                    continue
                print(f"{pred.t_end / 1e6:8.3f} s  window {pred.label:<16} {pred.confidence:4.2f}"
                      f"  fused({fusion.fused}) {fused.label:<16} {fused.confidence:4.2f}")
        except KeyboardInterrupt:
            pass
    print(f"{fusion.episodes} contact episodes, {stream.stats.predictions} windows classified")


if __name__ == "__main__":
    main()
