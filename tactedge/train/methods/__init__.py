"""The self-supervised methods, each a short composition of the parts beside it.

=========  ========================================================  =================
method     what it learns from                                       file
=========  ========================================================  =================
``ae``     the whole window, reconstructed (L2)                      ``ae.py``
``mae``    the window with time blocks hidden; L2 on hidden steps    ``mae.py``
``jepa``   latent targets of an EMA encoder from a sparse context    ``jepa.py``
=========  ========================================================  =================

Parts: ``latent.py`` (prepool | reshape latent), ``decoder.py``, ``sparse.py``
(masked conv encoder, visible-only BatchNorm), ``predictor.py``, ``ema.py``
(``update_momentum``), ``batch.py`` (windows + masks). Masks come from
:mod:`tactedge.train.masks`, never from a method.
"""

from __future__ import annotations

from typing import Any

from tactedge.errors import ConfigError
from tactedge.train.methods.ae import AE
from tactedge.train.methods.jepa import JEPA
from tactedge.train.methods.latent import LatentSpec
from tactedge.train.methods.mae import MAE
from tactedge.train.model import ModelConfig, TacNetEncoder

__all__ = ["AE", "JEPA", "MAE", "METHODS", "Method", "build_method"]

METHODS = ("ae", "mae", "jepa")
Method = AE | MAE | JEPA


def build_method(name: str, encoder: TacNetEncoder, spec: LatentSpec, cfg: ModelConfig,
                 **options: Any) -> Method:
    """The method ``name`` around ``encoder`` (options: ``jepa_loss``, ``jepa_keep``)."""
    if name == "ae":
        return AE(encoder, spec, cfg)
    if name == "mae":
        return MAE(encoder, spec, cfg)
    if name == "jepa":
        return JEPA(encoder, spec, cfg, loss=options.get("jepa_loss", "l2"),
                    keep=options.get("jepa_keep", "target"))
    raise ConfigError(f"unknown pretraining method {name!r}; choose one of {list(METHODS)}")
