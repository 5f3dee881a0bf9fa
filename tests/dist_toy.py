"""A JEPA-shaped toy pretraining run, single-process or one rank of a gloo group.

It has every part that makes data-parallel pretraining hard: BatchNorm in the
trained encoder *and* in the EMA target encoder, masks drawn per step for the
global batch, uneven shards (batch 13 over two ranks), Adam, and the project's
own loop. :func:`run` returns the per-step losses and the final weights.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tactedge.data.synth import synthesize
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import Normalizer
from tactedge.train.distributed import (
    SINGLE,
    DistContext,
    ShardedReader,
    global_batchnorm,
    init_distributed,
    wrap,
)
from tactedge.train.loop import LoopConfig, StepContext, StepOut, seed_everything, train_loop
from tactedge.train.model import ModelConfig, build_encoder
from tactedge.train.schedules import cosine_schedule

LENGTH, BATCH, EPOCHS, SEED = 64, 13, 5, 3  # 48 samples: batches 13, 13, 13, 9 -> 20 steps


class Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        cfg = ModelConfig(length=LENGTH, taxels=4, classes=0, channels=(4, 8, 8))
        self.context = build_encoder(cfg)
        self.pred = nn.Sequential(nn.Conv2d(8, 8, 1, bias=False), nn.BatchNorm2d(8), nn.ReLU(),
                                  nn.Conv2d(8, 8, 1))

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.pred(self.context.forward_features(x, "prepool"))
        return out


def run(ctx: DistContext = SINGLE) -> dict[str, Any]:
    torch.set_num_threads(1)
    ds = synthesize(materials=2, per_class=24, seed=1, length=LENGTH,
                    geometry=SensorGeometry(rows=2, cols=2))
    n = ds.samples.shape[0]
    norm = Normalizer.fit(np.asarray(ds.samples.reshape(n, LENGTH, 4), np.float32),
                          adc_max=ds.geometry.adc_max)
    reader = ShardedReader(ds, norm, np.arange(n, dtype=np.int64), ctx)
    seed_everything(SEED)
    net = global_batchnorm(Toy())
    target = copy.deepcopy(net.context).requires_grad_(False)
    model = wrap(net, ctx)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses: list[float] = []

    def step(batch: np.ndarray[Any, Any], sc: StepContext) -> StepOut:
        rng = np.random.default_rng([SEED, 11, sc.epoch, sc.step])
        visible = rng.random((len(batch), LENGTH)) > 0.4  # the global batch's masks
        rows, x = reader.read(batch)
        m = torch.from_numpy(visible[rows]).to(x.dtype)[:, None, :, None]
        with torch.no_grad():
            t = F.layer_norm(target.forward_features(x, "prepool").transpose(1, 3), (8,))
        p = F.layer_norm(model(x * m).transpose(1, 3), (8,))
        loss = F.mse_loss(p, t)
        out = ctx.step_out(loss, x.shape[0], len(batch))
        losses.append(float(out.loss.detach()))
        return out

    @torch.no_grad()
    def ema(sc: StepContext) -> None:
        mom = cosine_schedule(sc.global_step, sc.max_steps, 0.996, 1.0)
        for pt, pc in zip(target.parameters(), net.context.parameters(), strict=True):
            pt.mul_(mom).add_(pc.detach(), alpha=1 - mom)

    train_loop(net, opt, n, step, lambda sc: 1e-3, LoopConfig(EPOCHS, BATCH, SEED),
               after_step=ema, progress=False)
    return {"losses": losses,
            "target": {k: v.tolist() for k, v in target.state_dict().items()},
            "context": {k: v.tolist() for k, v in net.state_dict().items()}}


def rank_main(rank: int, world: int, port: int, out_dir: str) -> None:
    """One rank of a gloo group on 127.0.0.1:``port``; writes ``rank<r>.json``."""
    import json

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    ctx = init_distributed("cpu")
    try:
        res = run(ctx)
    finally:
        torch.distributed.destroy_process_group()
    with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as f:
        json.dump(res, f)
