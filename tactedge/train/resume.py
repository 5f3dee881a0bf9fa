"""Epoch checkpoints: a training run that is killed continues from its last finished epoch.

A ``cpu``-profile cell of the Table II grid pretrains for one to two hours on a
2-core machine; a reboot, an OOM kill or a closed session used to throw all of
it away. With ``train_loop(..., resume=Resume(path, identity))`` the loop
writes, atomically after every epoch, everything the next epoch depends on:

* the module's and the optimizer's state (the JEPA target encoder and the
  BatchNorm statistics are buffers of the module, so they come along);
* the random streams: the batch-order generator, torch's CPU (and CUDA) generator
  (dropout) and Python's ``random``; masks are drawn from ``(seed, epoch, step)``
  and need no state;
* the loop's own bookkeeping: the history, the best score, its state and epoch,
  the epochs since the best (patience) and how the run ended if it did;
* the time spent so far, per segment (the epochs one process ran, its CPU label,
  wall and CPU seconds), so a resumed run's cost is the sum, not the last part.

Resumed on the same kind of machine, a run continues bit for bit as if it had
never stopped (``tests/test_train_resume.py``). A checkpoint whose ``identity``
(what the caller says the run is: data, split, seed, profile, model, device
type, precision, code version) differs from the request is not used: it is
renamed ``NAME.refused`` and the run starts from epoch 1, with a line saying
which key differed. An unreadable one is set aside the same way. The caller
removes the checkpoint once the run's result is safely written
(:func:`discard`).

A run started without ``--resume`` keeps one too, at the stop: with
``Resume(..., every_epoch=False)`` the loop neither reads a checkpoint nor writes
one after each epoch; it holds a copy of the last finished epoch's state in memory
and writes it only when a signal stops the run, so the same command with
``--resume`` goes on from there.
"""

from __future__ import annotations

import io
import json
import os
import random
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from tactedge._atomic import atomic_write_bytes
from tactedge.errors import ConfigError
from tactedge.runtime.integrity import file_sha256

if TYPE_CHECKING:
    from tactedge.train.loop import LoopResult

__all__ = ["CHECKPOINT_NAME", "RESUME_FORMAT", "Resume", "checkpoint_for", "data_identity",
           "discard", "refuse_to_replace", "resumed_summary"]

RESUME_FORMAT = "tactedge-resume/1"
CHECKPOINT_NAME = "resume.pt"  # inside the run's OUT (``tactedge train|pretrain --resume``)


def _canonical(identity: Mapping[str, Any]) -> str:
    return json.dumps(identity, sort_keys=True, default=str)


@dataclass(frozen=True)
class Resume:
    """Where a run keeps its epoch checkpoint, and what run it is."""

    path: Path
    identity: Mapping[str, Any]  # JSON-able; compared key by key on load
    # True: go on from a checkpoint at ``path`` and write one after every epoch (--resume);
    # False: start from epoch 1 and write one only when a signal stops the run
    every_epoch: bool = True

    def encode(self, state: dict[str, Any]) -> bytes:
        """The checkpoint file's bytes for ``state`` (tensors copied out as they are now)."""
        buf = io.BytesIO()
        torch.save({"format": RESUME_FORMAT, "identity": _canonical(self.identity), **state},
                   buf)
        return buf.getvalue()

    def write(self, data: bytes) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.path, data)

    def save(self, state: dict[str, Any]) -> None:
        self.write(self.encode(state))

    def load(self, say: Callable[[str], None]) -> dict[str, Any] | None:
        """The saved state, or None (no checkpoint, or one set aside with a line to ``say``)."""
        if not self.path.exists():
            return None
        try:
            state: Any = torch.load(self.path, map_location="cpu", weights_only=True)
            if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT:
                raise ValueError(f"not a {RESUME_FORMAT} checkpoint")
            saved = json.loads(state["identity"])
        except Exception as e:  # any unreadable file: set aside, start over
            self._refuse(say, f"it cannot be read ({type(e).__name__}: {e})")
            return None
        differs = _difference(saved, json.loads(_canonical(self.identity)))
        if differs:
            self._refuse(say, f"it belongs to another run ({differs})")
            return None
        return state

    def _refuse(self, say: Callable[[str], None], why: str) -> None:
        aside = self.path.with_name(self.path.name + ".refused")
        os.replace(self.path, aside)
        say(f"not resuming from {self.path}: {why}; kept as {aside.name}, starting over")


def _difference(saved: dict[str, Any], wanted: dict[str, Any]) -> str:
    keys = sorted(set(saved) | set(wanted))
    diff = [k for k in keys if saved.get(k) != wanted.get(k)]
    if not diff:
        return ""
    k = diff[0]
    more = f" and {len(diff) - 1} more" if len(diff) > 1 else ""
    return f"{k}: {saved.get(k)!r} there, {wanted.get(k)!r} here{more}"


def checkpoint_for(out: Path, wanted: bool) -> Path | None:
    """The commands' ``--resume``: ``OUT/resume.pt``; without it None, with a note when an
    unfinished run left its checkpoint there (so a forgotten flag does not go unnoticed)."""
    path = Path(out) / CHECKPOINT_NAME
    if wanted:
        return path
    if path.exists():
        print(f"note: {path} is the epoch checkpoint of an unfinished run; add --resume to "
              "go on from it (this run starts from epoch 1)", file=sys.stderr)
    return None


def refuse_to_replace(out: Path, what: str, force: bool, resume: Path | None) -> None:
    """Refuse to replace the ``what`` (a run, an encoder) that ``OUT`` holds without --force.
    A run asked to resume that has its checkpoint may: what OUT holds is then its own
    cut-short result (Ctrl-C writes one). A refusal says how to go on when it can."""
    if not (Path(out) / "config.json").exists() or force:
        return
    if resume is not None and Path(resume).exists():
        return
    if (Path(out) / CHECKPOINT_NAME).exists():
        raise ConfigError(f"{out} holds {what} cut short, with its epoch checkpoint "
                          f"{CHECKPOINT_NAME}: add --resume to go on from it, or --force to "
                          "start over")
    raise ConfigError(f"{out} already holds {what}; choose another --out (or --force)")


def discard(path: Path | None) -> None:
    """Remove a run's checkpoint once its result is written (absent is fine)."""
    if path is not None:
        Path(path).unlink(missing_ok=True)


def rng_state() -> dict[str, Any]:
    """Every random stream a training step may draw from, as saved tensors and tuples."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def data_identity(path: Path) -> dict[str, Any]:
    """A data file by content (a regenerated identical file still matches)."""
    return {"sha256": file_sha256(path), "bytes": Path(path).stat().st_size}


def resumed_summary(result: LoopResult) -> dict[str, Any] | None:
    """For a run's timing record: None for a run in one process, else what came before."""
    if result.resumed_epochs == 0:
        return None
    return {"epochs": result.resumed_epochs, "seconds": round(result.prior_seconds, 3),
            "cpu_seconds": round(result.prior_cpu_seconds, 3),
            "segments": [dict(s) for s in result.segments]}
