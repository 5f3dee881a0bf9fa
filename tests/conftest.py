from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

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
