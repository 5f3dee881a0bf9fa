"""Stream live predictions from a skin and print them.

    python examples/stream_predictions.py                       # simulated skin, material 3
    python examples/stream_predictions.py hid://1209:0001 --model my.onnx

Any source URL works (sim://, hid://VID:PID, usb://VID:PID, replay://PATH). Ctrl-C stops.
"""

from __future__ import annotations

import argparse
import itertools

import tactedge as te


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url", nargs="?", default="sim://?material=3&seed=1&speed=1")
    parser.add_argument("--model", default=None, help="bundle (.onnx); default: the shipped one")
    parser.add_argument("--count", type=int, default=12, help="stop after this many (0 = never)")
    args = parser.parse_args()

    clf = te.Classifier.load(args.model or te.default_model_path())
    with te.open_sensor(args.url) as skin:
        # stream() refuses (BundleGeometryError) a skin whose grid/rate/ADC the model can't use.
        predictions = clf.stream(skin)
        limited = itertools.islice(predictions, args.count or None)
        try:
            for pred in limited:
                print(
                    f"{pred.t_end / 1e6:8.3f} s  {pred.label:<16} {pred.confidence:5.2f}"
                    f"  latency {pred.latency_ms:6.2f} ms"
                )
        except KeyboardInterrupt:
            pass
        s = predictions.stats
        print(f"{s.predictions} predictions, {s.frames} frames, {s.lost_frames} lost, "
              f"{s.dropped_gap} windows dropped across gaps")


if __name__ == "__main__":
    main()
