from __future__ import annotations

import os
import signal

import pytest
from hypothesis import HealthCheck, settings

from tactedge import preprocess as pp
from tactedge.preprocess import reference as ref

# Tests never depend on timing: no hypothesis deadlines, and a fixed profile so CI is repeatable.
settings.register_profile(
    "ci",
    deadline=None,
    derandomize=True,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("dev", deadline=None, max_examples=60)
settings.load_profile(os.environ.get("TACTEDGE_HYPOTHESIS", "ci"))

# A suite started in the background by a non-interactive shell (`cmd &`, nohup, some CI
# runners) inherits SIGINT ignored, and so would every command the tests start: Python
# keeps an inherited SIG_IGN, so the Ctrl-C tests' children would never see their
# SIGINT (the CLI rightly leaves an ignored SIGINT ignored, as a background job should).
# Any handler here is reset to the default across exec, so the children get Python's
# usual KeyboardInterrupt.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Preprocessing tests run on both backends: the C core (when built) and the numpy reference.
BACKENDS = [pytest.param(ref, id="numpy")]
if pp.BACKEND == "c":
    BACKENDS.insert(0, pytest.param(pp, id="c"))


@pytest.fixture(params=BACKENDS)
def be(request):  # type: ignore[no-untyped-def]
    return request.param
