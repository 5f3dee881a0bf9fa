"""Build hook: compiles the C preprocessing core and the peak microbenchmark (csrc/)
through cffi.

All metadata lives in pyproject.toml; cffi_modules is a setup() keyword,
which is the only reason this file exists.
"""

import os

from setuptools import setup

# TACTEDGE_BUILD_C=0: no compiler on this machine; tactedge.preprocess then warns
# and runs on its numpy reference. Anything else builds the core or fails loudly.
BUILD_C = os.environ.get("TACTEDGE_BUILD_C", "1") != "0"

setup(cffi_modules=["csrc/build_core.py:ffibuilder", "csrc/build_core.py:peak_builder"]
      if BUILD_C else [])
