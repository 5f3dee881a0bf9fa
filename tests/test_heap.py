"""tactedge._heap: a training process reuses freed blocks instead of faulting them in again.

Counted in page faults (``getrusage``), never in time: each setting runs in its own
interpreter, because glibc's allocator settings are process-wide and one-way."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")

BLOCK_MB, ROUNDS = 64, 20
PAGES = BLOCK_MB * 2**20 // 4096

# Allocate, touch and free one large block ROUNDS times, like a training step's
# activations; report the minor page faults of the loop alone.
_PROBE = f"""
import ctypes, json, resource
from tactedge import _heap
kept = _heap.keep_freed_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
size = {BLOCK_MB} << 20
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range({ROUNDS}):
    p = libc.malloc(size)
    libc.memset(p, i, size)
    libc.free(p)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({{"kept": kept, "recorded": _heap.freed_memory(), "faults": faults}}))
"""


def _probe(keep: str | None) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k != "TACTEDGE_KEEP_FREED_MEMORY"}
    if keep is not None:
        env["TACTEDGE_KEEP_FREED_MEMORY"] = keep
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                         text=True, check=True)
    result: dict[str, object] = json.loads(out.stdout)
    return result


@pytest.mark.slow
def test_kept_freed_memory_faults_a_reused_block_in_once_not_every_time() -> None:
    kept, returned = _probe(None), _probe("0")
    assert kept["kept"] is True and kept["recorded"] == "kept"
    assert returned["kept"] is False and returned["recorded"] == "returned"
    # glibc's default maps a 64 MB block afresh each round: every page faults every time
    assert int(returned["faults"]) >= 0.9 * ROUNDS * PAGES  # type: ignore[call-overload]
    # kept: the first round faults the block in, the other 19 reuse it
    assert int(kept["faults"]) <= 2 * PAGES  # type: ignore[call-overload]


@pytest.mark.slow
def test_a_training_loop_keeps_freed_memory_and_says_so_per_process() -> None:
    torch = pytest.importorskip("torch")
    from tactedge._heap import KEEP_ENV
    from tactedge.train.loop import LoopConfig, StepOut, train_loop

    if os.environ.get(KEEP_ENV) == "0":
        pytest.skip(f"{KEEP_ENV}=0 in this environment")
    torch.manual_seed(0)
    model = torch.nn.Linear(2, 1)
    x = torch.linspace(-1, 1, 40).reshape(20, 2)

    def step(idx, ctx):  # type: ignore[no-untyped-def]
        loss = model(x[torch.from_numpy(idx)]).pow(2).mean()
        return StepOut(loss, int(idx.size), {})

    result = train_loop(model, torch.optim.SGD(model.parameters(), lr=0.1), 20, step,
                        lambda c: 0.05, LoopConfig(epochs=2, batch_size=8, seed=0),
                        progress=False)
    assert [s["freed_memory"] for s in result.segments] == ["kept"]


@pytest.mark.slow
def test_the_heap_benchmark_runs_both_settings_and_finds_the_same_weights() -> None:
    out = subprocess.run([sys.executable, "-m", "tactedge.bench.heap", "--methods", "none",
                          "--rounds", "1", "--json"],
                         # a hang guard only: two cpu-profile epochs take minutes on a
                         # loaded 2-core machine, and nothing here asserts a time
                         capture_output=True, text=True, check=True, timeout=3600)
    row = json.loads(out.stdout)["methods"]["none"]
    assert row["same_weights"] is True and row["recorded"] == ["kept", "returned"]
    # each setting did what it says: fewer page faults where freed blocks are kept
    assert row["kept"]["minflt"] < row["returned"]["minflt"]
