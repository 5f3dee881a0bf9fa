"""Time-block masks: exact ratios and block counts, time spans only, seeded per step."""

from __future__ import annotations

import numpy as np
import pytest

from tactedge.errors import ConfigError
from tactedge.train.masks import MaskSettings, TimeBlockMasker, latent_cells


def _runs(mask: np.ndarray) -> int:
    """Number of maximal runs of True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    return int((np.diff(m) == 1).sum())


def test_latent_cells() -> None:
    assert latent_cells(1000, pools=(10, 10)).tolist()[::100] == list(range(10))
    assert latent_cells(150, pools=(6, 6))[-1] == 4  # 150 -> 25 -> 5 positions, ceil mode
    assert latent_cells(1000, positions=16)[-1] == 15
    with pytest.raises(ConfigError):
        latent_cells(10, pools=(2,), positions=3)


@pytest.mark.parametrize("ratio", [0.7, 0.75, 0.8])
def test_mae_mask_hides_the_ratio_in_n_time_blocks(ratio: float) -> None:
    masker = TimeBlockMasker(latent_cells(1000, pools=(10, 10)), MaskSettings(mae_ratio=ratio))
    m = masker.mae(16, seed=0, epoch=1, step=1)
    assert m.visible.shape == (16, 1000) and m.targets.shape == (16, 0, 10)
    hidden = ~m.visible
    assert np.allclose(hidden.mean(axis=1), ratio, rtol=0, atol=1e-9)
    assert all(_runs(h) == 3 for h in hidden)
    # An encoded position is visible iff any step under it is.
    want = np.stack([[v[c * 100:(c + 1) * 100].any() for c in range(10)] for v in m.visible])
    assert (m.visible_latent == want).all()
    assert not m.visible_latent.all()  # 75 % in 3 blocks always hides whole positions


def test_jepa_targets_cover_the_encoded_sequence_and_leave_the_context() -> None:
    cells = latent_cells(1000, pools=(10, 10))
    masker = TimeBlockMasker(cells, MaskSettings())
    m = masker.jepa(32, seed=3, epoch=2, step=5)
    assert m.targets.shape == (32, 4, 10)
    sizes = m.targets.sum(axis=2)
    assert (sizes == 2).all()  # 15–20 % of 10 positions
    assert all(_runs(t) == 1 for t in m.targets.reshape(-1, 10))  # each target is one block
    covered: np.ndarray = np.asarray(m.targets.any(axis=1))
    assert not (m.visible & covered[:, cells]).any()  # no context step under a target
    assert not (m.visible_latent & covered).any()
    assert m.visible.any(axis=1).all()
    assert (m.visible.mean(axis=1) <= 0.4 + 1e-9).all()  # context hides >= 60 %


def test_masks_are_a_function_of_seed_epoch_step() -> None:
    masker = TimeBlockMasker(latent_cells(1000, pools=(10, 10)))
    a, b = masker.jepa(8, 0, 1, 2), masker.jepa(8, 0, 1, 2)
    assert (a.visible == b.visible).all() and (a.targets == b.targets).all()
    for other in (masker.jepa(8, 1, 1, 2), masker.jepa(8, 0, 2, 2), masker.jepa(8, 0, 1, 3)):
        assert not (other.visible == a.visible).all()
    assert (masker.mae(4, 0, 1, 2).visible != masker.mae(4, 0, 1, 3).visible).any()


@pytest.mark.parametrize("ratio", [0.0, 1.0, -0.2, 1.5, float("nan")])
def test_ratio_outside_open_interval_is_refused(ratio: float) -> None:
    cells = latent_cells(1000, pools=(10, 10))
    with pytest.raises(ConfigError, match=f"MAE mask ratio {ratio} must lie strictly"):
        TimeBlockMasker(cells, MaskSettings(mae_ratio=ratio))
    with pytest.raises(ConfigError, match=f"context mask ratio {ratio}"):
        TimeBlockMasker(cells, MaskSettings(context_ratio=ratio))


def test_targets_that_do_not_fit_are_refused() -> None:
    cells = latent_cells(1000, pools=(10, 10))
    with pytest.raises(ConfigError, match="5 target blocks of up to 2 positions"):
        TimeBlockMasker(cells, MaskSettings(targets=5))
    with pytest.raises(ConfigError, match="up to 4 positions"):
        TimeBlockMasker(cells, MaskSettings(target_scale=(0.3, 0.4)))
    with pytest.raises(ConfigError, match="target scale"):
        TimeBlockMasker(cells, MaskSettings(target_scale=(0.3, 0.2)))
    with pytest.raises(ConfigError, match="cannot be 9 separate blocks"):
        TimeBlockMasker(latent_cells(20, positions=20), MaskSettings(mae_ratio=0.9, blocks=9))
