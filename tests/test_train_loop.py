"""The shared training loop: best checkpoint, patience, lr per step and group, determinism."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

torch = pytest.importorskip("torch")

from collections.abc import Callable  # noqa: E402

from torch import Tensor, nn  # noqa: E402
from torch.optim import Optimizer  # noqa: E402

from tactedge.errors import ConfigError  # noqa: E402
from tactedge.train.loop import (  # noqa: E402
    Evaluation,
    LoopConfig,
    StepContext,
    StepOut,
    batches,
    train_loop,
)

X = torch.linspace(-1, 1, 40).reshape(20, 2)
Y = X @ torch.tensor([[2.0], [-1.0]])


def _setup(seed: int = 0) -> tuple[nn.Module, Optimizer]:
    torch.manual_seed(seed)
    model = torch.nn.Linear(2, 1)
    return model, torch.optim.SGD(model.parameters(), lr=0.1)


def _step(model: nn.Module, seen: list[StepContext]) -> Callable[..., StepOut]:
    def step(idx: npt.NDArray[np.int64], ctx: StepContext) -> StepOut:
        seen.append(ctx)
        it = torch.from_numpy(idx)
        loss = ((model(X[it]) - Y[it]) ** 2).mean()
        return StepOut(loss, int(idx.size), {"seen": float(idx.size)})
    return step


def test_best_epoch_is_kept_and_patience_stops() -> None:
    model, opt = _setup()
    scores = [0.1, 0.5, 0.3, 0.2, 0.4, 0.9]
    states: list[dict[str, Tensor]] = []

    def evaluate(epoch: int) -> Evaluation:
        states.append({k: v.clone() for k, v in model.state_dict().items()})
        return Evaluation((scores[epoch - 1],), {"val_score": scores[epoch - 1]})

    ctxs: list[StepContext] = []
    result = train_loop(model, opt, 20, _step(model, ctxs), lambda c: 0.05,
                        LoopConfig(epochs=6, batch_size=8, seed=1, patience=3),
                        evaluate=evaluate, progress=False)
    assert result.best_epoch == 2 and result.stopped == "early"
    assert len(result.history) == 5  # epochs 3, 4, 5 bring nothing better
    assert all(torch.equal(result.state[k], states[1][k]) for k in result.state)
    assert result.history[1]["val_score"] == 0.5 and result.history[0]["train_seen"] == 1.0
    # 20 samples in batches of 8: 8, 8, 4 -> 3 steps per epoch, numbered globally.
    assert [c.global_step for c in ctxs] == list(range(15))
    assert ctxs[-1].epoch == 5 and ctxs[-1].step == 3 and ctxs[0].max_steps == 18


def test_lr_per_step_and_group_scale() -> None:
    model, _ = _setup()
    opt = torch.optim.SGD([{"params": [model.weight], "lr_scale": 0.5},
                           {"params": [model.bias]}], lr=1.0)
    lrs: list[tuple[float, float]] = []

    def after(ctx: StepContext) -> None:
        lrs.append((opt.param_groups[0]["lr"], opt.param_groups[1]["lr"]))

    result = train_loop(model, opt, 20, _step(model, []), lambda c: 0.01 * (c.global_step + 1),
                        LoopConfig(epochs=2, batch_size=10, seed=0), after_step=after,
                        progress=False)
    assert lrs == [(pytest.approx(0.005 * s), pytest.approx(0.01 * s)) for s in (1, 2, 3, 4)]
    assert [h["lr"] for h in result.history] == [pytest.approx(0.01), pytest.approx(0.03)]
    assert result.best_epoch == 2  # no evaluation: the last epoch is kept


def test_same_seed_same_weights_other_seed_other_order() -> None:
    def run(seed: int) -> dict[str, Tensor]:
        model, opt = _setup()
        return train_loop(model, opt, 20, _step(model, []), lambda c: 0.1,
                          LoopConfig(epochs=3, batch_size=3, seed=seed), progress=False).state

    a, b, c = run(4), run(4), run(5)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_batches_and_refusals() -> None:
    assert [b.tolist() for b in batches(np.arange(5), 2)] == [[0, 1], [2, 3]]
    assert [b.tolist() for b in batches(np.arange(1), 2)] == [[0]]
    model, opt = _setup()
    with pytest.raises(ConfigError, match="at least 2"):
        train_loop(model, opt, 1, _step(model, []), lambda c: 0.1,
                   LoopConfig(epochs=1, batch_size=2, seed=0), progress=False)
    with pytest.raises(ConfigError):
        LoopConfig(epochs=0, batch_size=2, seed=0)
