"""What ``train`` and ``pretrain`` do once the loop returns: a stopped run says so and how
to go on, then exits 130 (Ctrl-C) or 143 (SIGTERM); under torchrun only rank 0 speaks."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tactedge._signals import raise_stop

__all__ = ["end_of_run", "main_rank"]


def main_rank() -> bool:
    """True in a plain process and in rank 0 of a torchrun job (``RANK``)."""
    return os.environ.get("RANK", "0") in ("", "0")


def end_of_run(config: Mapping[str, Any], resume: Path | None, out: str,
               what: str = "run") -> None:
    """Return for a finished run; for one a signal stopped, tell how to go on and re-raise."""
    m = config["metrics"]
    if m["stopped"] != "interrupted":
        return
    if main_rank():
        kept = f"{out} holds the best epoch so far ({m.get('best_epoch', '?')})" \
            if "best_epoch" in m else f"{out} holds the {what} as it was at the stop"
        if resume is not None:
            how = f"the same command with --resume goes on from {resume}"
        else:
            how = ("no epoch checkpoint was kept (the run had no --resume): run it with "
                   "--resume to go on after a stop, or --force to start over")
        print(f"stopped after epoch {m['epochs_run']}: {kept}; {how}", file=sys.stderr,
              flush=True)
    raise_stop()
