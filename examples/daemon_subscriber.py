"""Subscribe to a running `tactedge daemon` and act on what the hand touches.

    tactedge daemon --source 'sim://?material=3&seed=1' &     # or the systemd service
    python examples/daemon_subscriber.py                        # default socket
    python examples/daemon_subscriber.py /run/tactedge/tactedge.sock --count 20

It survives daemon restarts (it reconnects and reads the new hello). Ctrl-C stops.
"""

from __future__ import annotations

import argparse

import tactedge as te


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("socket", nargs="?", default=None, help="daemon socket (default: its own)")
    parser.add_argument("--count", type=int, default=0, help="stop after this many (0 = never)")
    parser.add_argument("--min-confidence", type=float, default=0.8)
    args = parser.parse_args()

    with te.DaemonClient(args.socket, events=["prediction", "model"]) as daemon:
        names = daemon.hello["model"]["class_names"]
        print(f"daemon {daemon.hello['daemon']}: {len(names)} materials, "
              f"stride {daemon.hello['stride']}")
        seen = 0
        try:
            for ev in daemon.events():
                if ev["event"] == "model":  # a reload: the class list may have changed
                    print("model:", "reloaded" if ev["ok"] else f"reload refused ({ev['reason']})")
                    continue
                if ev["event"] != "prediction":
                    continue
                seen += 1
                if ev.get("dropped"):
                    print(f"(missed {ev['dropped']} windows: this program was too slow)")
                if ev["label"] is None:
                    print(f"#{ev['seq']}: nothing in contact")
                elif ev["confidence"] >= args.min_confidence:
                    print(f"#{ev['seq']}: {ev['label']} ({ev['confidence']:.2f}, "
                          f"{ev['latency_ms']:.1f} ms)")
                else:
                    print(f"#{ev['seq']}: unsure ({ev['label']}? {ev['confidence']:.2f})")
                if args.count and seen >= args.count:
                    break
        except KeyboardInterrupt:
            pass
        print(f"{seen} predictions; the daemon dropped {daemon.dropped} for us")


if __name__ == "__main__":
    main()
