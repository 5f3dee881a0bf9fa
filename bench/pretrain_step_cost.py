"""Training-step cost of each pretraining method against supervised TacNet-II, side by side.

One optimizer step (forward, backward, Adam) on a batch of 64 random 1000 × 16 windows,
1 torch thread; the fastest of 2 rounds × 4 timed steps per method, interleaved, so
background load hits every method alike. Prints ms per sample and the ratio to the
supervised step (what one epoch costs relative to one fine-tuning epoch).

    python -m tactedge.bench.pretrain_step_cost [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from tactedge.train.masks import MaskSettings, TimeBlockMasker
from tactedge.train.methods import build_method
from tactedge.train.methods.batch import MethodBatch
from tactedge.train.methods.latent import latent_spec
from tactedge.train.model import ModelConfig, build_encoder, build_model

B, L, T, REPS = 64, 1000, 16, 4


class _Ctx:
    def __init__(self, step: int) -> None:
        self.global_step, self.max_steps = step, 100


def _ms_per_sample(name: str, x: torch.Tensor) -> float:
    module: torch.nn.Module
    loss_of: Callable[[int], torch.Tensor]
    if name == "supervised":
        model = build_model(ModelConfig(length=L, taxels=T, classes=36))
        y = torch.randint(0, 36, (B,))
        module = model

        def loss_of(step: int) -> torch.Tensor:
            return F.cross_entropy(model(x)[0], y)
    else:
        cfg = ModelConfig(length=L, taxels=T, classes=0)
        spec = latent_spec(cfg, "prepool", 16)
        method = build_method(name, build_encoder(cfg), spec, cfg)
        masker = TimeBlockMasker(spec.cells(), MaskSettings())
        module = method

        def loss_of(step: int) -> torch.Tensor:
            masks = None if method.masks is None else getattr(masker, method.masks)(B, 0, 1, step)
            loss: torch.Tensor = method(MethodBatch.of(x, masks))[0]
            return loss
    opt = torch.optim.Adam([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    module.train()
    times = []
    for step in range(REPS + 1):  # the first step warms up
        t0 = time.perf_counter()
        loss = loss_of(step + 1)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        after = getattr(module, "after_step", None)
        if after is not None:
            after(_Ctx(step))
        times.append(time.perf_counter() - t0)
    return min(times[1:]) / B * 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    x = torch.randn(B, 1, L, T)
    names = ("supervised", "ae", "mae", "jepa")
    best = {n: _ms_per_sample(n, x) for n in names}
    for _ in range(1):  # a second interleaved round
        for n in names:
            best[n] = min(best[n], _ms_per_sample(n, x))
    out = {n: {"ms_per_sample": round(v, 2), "vs_supervised": round(v / best["supervised"], 2)}
           for n, v in best.items()}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for n, v in out.items():
            print(f"{n:10s} {v['ms_per_sample']:7.1f} ms/sample/step  "
                  f"x{v['vs_supervised']:.2f} vs supervised")


if __name__ == "__main__":
    main()
