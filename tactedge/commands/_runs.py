"""What ``train`` and ``pretrain`` do once the loop returns: a stopped run says so and how
to go on, then exits 130 (Ctrl-C) or 143 (SIGTERM); under torchrun only rank 0 speaks."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tactedge._signals import raise_stop

__all__ = ["end_of_run", "main_rank", "under_torchrun"]


def main_rank() -> bool:
    """True in a plain process and in rank 0 of a torchrun job (``RANK``)."""
    return os.environ.get("RANK", "0") in ("", "0")


def under_torchrun() -> bool:
    """True in a rank of a torchrun job of more than one process (``WORLD_SIZE``)."""
    return int(os.environ.get("WORLD_SIZE", "1") or "1") > 1


def end_of_run(config: Mapping[str, Any], resume: Path | None, out: str,
               what: str = "run", at_stop: Path | None = None) -> None:
    """Return for a finished run; for one a signal stopped, tell how to go on and re-raise.
    ``resume``: the run's ``--resume`` checkpoint; ``at_stop``: the one a run without it
    writes when a signal stops it (``OUT/resume.pt``)."""
    m = config["metrics"]
    if m["stopped"] != "interrupted":
        return
    if main_rank():
        kept = f"{out} holds the best epoch so far ({m.get('best_epoch', '?')})" \
            if "best_epoch" in m else f"{out} holds the {what} as it was at the stop"
        if resume is not None or (at_stop is not None and Path(at_stop).exists()):
            how = f"the same command with --resume goes on from {resume or at_stop}"
        elif under_torchrun():
            how = ("epoch checkpoints are not kept under torchrun: run it again with --force "
                   "to start over, or in one process with --resume to keep them")
        else:
            how = ("no epoch checkpoint was kept (the run had no --resume): run it with "
                   "--resume to go on after a stop, or --force to start over")
        print(f"stopped after epoch {m['epochs_run']}: {kept}; {how}", file=sys.stderr,
              flush=True)
    raise_stop()
