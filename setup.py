"""Build hook: compiles the C preprocessing core (csrc/) through cffi.

All metadata lives in pyproject.toml; cffi_modules is a setup() keyword,
which is the only reason this file exists.
"""

from setuptools import setup

setup(cffi_modules=["csrc/build_core.py:ffibuilder"])
