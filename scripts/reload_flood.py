"""A client floods the daemon with valid reload requests; another reads predictions.

``python scripts/reload_flood.py [N]``: the real daemon (``python -m tactedge daemon``,
the shipped model, ``sim://`` in real time at 750 Hz, stride 75) with a copy of the
shipped model in its ``--models-dir``; one client reads predictions, another sends N
(default 20) ``reload`` requests of that copy in one write and waits for the N
replies. Prints how long the replies took and how many preparations ran, the
reader's end-to-end latency before and during the flood, the longest gap between
its predictions, and what the skin lost (``docs/results/daemon.md``, "Reloads off the
serving loop"). Run it against another source tree with ``PYTHONPATH=TREE``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from daemon_harness import Daemon  # noqa: E402

from tactedge.runtime.bundle import default_model_path  # noqa: E402


def main(n: int) -> None:
    tmp = Path(tempfile.mkdtemp())
    models = tmp / "models"
    models.mkdir()
    shutil.copy(default_model_path(), models / "m.onnx")
    d = Daemon(tmp, "--source", "sim://?rate=750&seed=1&material=5", "--stride", "75",
               "--models-dir", str(models), watchdog_usec=None)
    try:
        reader = d.client()
        reader.send('subscribe {"events": ["prediction"]}')
        seen: list[tuple[float, float]] = []  # (arrival, end to end ms)
        stop = threading.Event()

        def read() -> None:
            while not stop.is_set():
                ev = reader.read()
                now = time.monotonic()
                if ev.get("event") == "prediction":
                    seen.append((now, (now - ev["t_host"]) * 1e3))

        threading.Thread(target=read, daemon=True).start()
        time.sleep(3.0)
        flood = d.client()
        flood.reply('subscribe {"events": []}')
        t0 = time.monotonic()
        flood.send(b"\n".join(b'reload {"model": "m.onnx", "id": %d}' % i for i in range(n)))
        replies = [flood.read() for _ in range(n)]
        t1 = time.monotonic()
        time.sleep(3.0)
        st = flood.reply("status")["status"]
        stop.set()
        before = [ms for t, ms in seen if t < t0]
        during = [ms for t, ms in seen if t0 <= t <= t1 + 0.2]
        gap = float(np.diff([t for t, _ in seen]).max()) * 1e3
        worst = f"{max(during):.1f} ms" if during else "none came"
        print(f"{n} reload requests answered in {t1 - t0:.3f} s; ok "
              f"{sum(bool(r['ok']) for r in replies)}; preparations {st['reloads']}")
        print(f"reader end to end before: p50 {np.median(before):.2f} ms, max "
              f"{max(before):.2f} ms; during the flood: {len(during)} predictions, max {worst}; "
              f"longest gap between predictions {gap:.0f} ms")
        c = st["source"]["counters"]
        print(f"skin: frames lost {c.get('lost')}, gaps {c.get('gaps')}, "
              f"overruns {c.get('overruns')}")
    finally:
        d.stop()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20)
