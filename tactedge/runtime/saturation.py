"""Whether this CPU's int8 kernels saturate, measured on the CPU itself, and what that
means for a bundle.

onnxruntime's x86 int8 convolutions multiply uint8 activations by int8 weights. With
VNNI (``VPDPBUSD``) the products are summed in 32 bits. Without it (AVX2, and
AVX-512 without VNNI) the kernels use ``VPMADDUBSW``, which adds each *pair* of
products in a saturating 16-bit lane: ``255·127 + 255·127 = 64770`` becomes 32767.
A bundle whose uint8 inputs reach 255 against 8-bit weights then computes other
logits than the int8 model it is, enough to change which class wins on some windows
(``docs/export.md``, "CPUs without VNNI"): a wrong answer that no error message would
ever show, which is why the runtime checks rather than trusts.

The CPU flags are not asked: which kernel runs depends on the CPU, the onnxruntime
build and its dispatch. A 238-byte ``QLinearConv`` (two inputs of 255, two weights of
127) is run once per process instead: exact arithmetic gives 200, a saturating kernel
101. Bundles exported ``portable`` (the default since) cannot saturate: the first
layer's input is on a 7-bit grid (``2·127·127 = 32258 < 2¹⁵``) and every later layer
has 7-bit weights (``2·255·64 = 32640``); ``reduce_range`` bundles likewise.

For a bundle that can saturate, onnxruntime has a remedy of its own: the session entry
``session.x64quantprecision = 1`` turns the int8 weights into uint8 (plus 128) when the
session is built and runs its uint8×uint8 kernels, which widen to 16 bits before they
multiply and cannot saturate. Whether it works on this CPU and build is measured the
same way, the probe run once more in that mode (:func:`precise_kernels_exact`); where it
gives 200 the runtime builds such bundles' sessions in it: slower than the saturating
kernels, but exact, and much faster than the graph unfused, since it keeps the fused
int8 kernels (figures for named CPUs: ``docs/results/export.md``).
Where it does not, the graph runs unfused, as written.
"""

from __future__ import annotations

import base64
import functools
import logging
from typing import Any

import numpy as np

from tactedge.runtime import sessions

__all__ = ["PRECISE_KEY", "PROBE_MODEL", "bundle_warnings", "precise_kernels_exact",
           "probe_value", "u8s8_saturates"]

log = logging.getLogger(__name__)

# QLinearConv: x uint8 [1, 2, 1, 1], w int8 [1, 2, 1, 1] = 127, all scales 1 except
# y_scale = 64770 / 200, zero points 0; made with onnx.helper. tests/test_runtime_saturation.py
# parses it with the onnx package and checks the node and its constants.
PROBE_MODEL = base64.b64decode(
    "CAgSCHRhY3RlZGdlOtkBCi4KAXgKAnhzCgJ4egoBdwoCd3MKAnd6CgJ5cwoCeXoSAXkiC1FMaW5lYXJDb252"
    "Eg91OHM4X3BhaXJfcHJvYmUqEQgBCAIIAQgBEANCAXdKAn9/KgwQAUICeHNKBAAAgD8qCRACQgJ4ekoBACoM"
    "EAFCAndzSgQAAIA/KgkQA0ICd3pKAQAqDBABQgJ5c0oEzeyhQyoJEAJCAnl6SgEAWhsKAXgSFgoUCAISEAoC"
    "CAEKAggCCgIIAQoCCAFiGwoBeRIWChQIAhIQCgIIAQoCCAEKAggBCgIIAUIECgAQDQ=="
)
EXACT, SATURATED = 200, 101  # the probe's output: 64770 / (64770/200); 32767 / (64770/200)
# onnxruntime's session entry for uint8×uint8 int8 kernels on x86 CPUs without VNNI.
PRECISE_KEY = "session.x64quantprecision"


def probe_value(precise: bool = False) -> int:
    """The probe's output on this CPU: 200 exact, 101 saturating (anything else: a
    kernel this module does not know). ``precise``: in onnxruntime's precise mode
    (:data:`PRECISE_KEY`)."""
    so = sessions.base_options(1)
    if precise:
        so.add_session_config_entry(PRECISE_KEY, "1")
    session = sessions.build(PROBE_MODEL, so, "the int8 saturation probe")
    y = session.run(None, {"x": np.full((1, 2, 1, 1), 255, np.uint8)})[0]
    return int(np.asarray(y).reshape(-1)[0])


@functools.lru_cache(maxsize=1)
def u8s8_saturates() -> bool | None:
    """True where this CPU's int8 convolutions saturate pair sums at 16 bits, False where
    they are exact, None where the probe could not tell (it never raises)."""
    try:
        value = probe_value()
    except Exception as exc:  # a probe must never keep a model from loading
        log.debug("int8 saturation probe failed: %s", exc)
        return None
    if value == EXACT:
        return False
    if value == SATURATED:
        return True
    log.debug("int8 saturation probe gave %d (exact %d, saturating %d)", value, EXACT, SATURATED)
    return None


@functools.lru_cache(maxsize=1)
def precise_kernels_exact() -> bool:
    """True where onnxruntime's precise mode (:data:`PRECISE_KEY`) gives the probe's exact
    result on this CPU, so that a bundle at risk can keep fused int8 kernels; False
    where it does not or the probe failed (it never raises)."""
    try:
        value = probe_value(precise=True)
    except Exception as exc:
        log.debug("int8 precise-mode probe failed: %s", exc)
        return False
    return value == EXACT


def bundle_warnings(precision: str, report: dict[str, Any]) -> tuple[str, ...]:
    """What a user must know before trusting this bundle's outputs on this CPU."""
    if precision != "int8":
        return ()
    parent = report.get("parent")  # a recalibrated bundle runs its parent's graph
    quant = report.get("quantization",
                       parent.get("quantization") if isinstance(parent, dict) else None)
    quant = quant if isinstance(quant, dict) else {}
    if quant.get("portable") is True or quant.get("reduce_range") is True:
        return ()  # built so that no pair can reach the limit
    if not u8s8_saturates():
        return ()
    # What the runtime does instead (tactedge.runtime.bundle.session_options), and its
    # cost measured on the model shipped until 2026-12-23, on an AMD EPYC with AVX2 only
    # (docs/export.md).
    remedy = ("onnxruntime's uint8×uint8 kernels (precise mode, checked exact here): the "
              "int8 model's result in 1.4× the time" if precise_kernels_exact() else
              "the graph unfused, as written: the int8 model's result in 2.4× the time")
    return (
        "this CPU's int8 kernels saturate (no VNNI: each pair of uint8×int8 products is "
        "summed in 16 bits) and this bundle was not exported for such CPUs (the logits of "
        "a bundle like it, tactedge's model until 2026-12-23, moved by 2.7 % RMS there, "
        "3 of 360 test windows changing class), "
        f"so it runs with {remedy} of the saturating kernels. "
        "Re-export the run with 'tactedge export RUN --precision int8' (portable by "
        "default), or as fp32, and time both here: which is faster on CPUs without "
        "VNNI depends on the CPU (docs/export.md, 'CPUs without VNNI')",
    )
