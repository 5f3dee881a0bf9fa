"""What machine a figure was measured on: benchmarks name the CPU beside every number."""

from __future__ import annotations

import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["cpu_details", "cpu_label", "cpu_model", "describe_cpu"]

# The instruction sets that decide how fast (and, for int8 without VNNI, how exactly) the
# model runs and trains: /proc/cpuinfo flag → the name figures are labelled with.
_ISA = (("amx_tile", "AMX"), ("avx512_bf16", "AVX-512 BF16"), ("avx512_vnni", "AVX-512 VNNI"),
        ("avx_vnni", "AVX-VNNI"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))


def _first_cpu(cpuinfo: Path) -> dict[str, str]:
    fields: dict[str, str] = {}
    try:
        for line in cpuinfo.read_text().splitlines():
            if not line.strip():
                if fields:
                    break  # the first processor's block only
                continue
            key, _, value = line.partition(":")
            fields.setdefault(key.strip().lower(), value.strip())
    except OSError:
        pass
    return fields


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name (``/proc/cpuinfo``; elsewhere what :mod:`platform` knows)."""
    name = _first_cpu(cpuinfo).get("model name")
    return name or platform.processor() or platform.machine() or "unknown"


def cpu_details(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """Model name, family and model numbers, and the instruction sets of :data:`_ISA` the
    CPU has. A VM's model name alone ("AMD EPYC") can stand for CPUs of very different
    speed, and with or without VNNI or bf16."""
    f = _first_cpu(cpuinfo)
    flags = set(f.get("flags", "").split())
    return {"model_name": cpu_model(cpuinfo), "family": f.get("cpu family"),
            "model": f.get("model"), "isa": [name for flag, name in _ISA if flag in flags]}


def cpu_label(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """:func:`cpu_model` with family/model and instruction sets, for figures:
    ``AMD EPYC (family 25 model 1; AVX2)``."""
    return describe_cpu(cpu_details(cpuinfo))


def describe_cpu(details: Mapping[str, Any]) -> str:
    """The label of :func:`cpu_label` for a :func:`cpu_details` record (e.g. a stored one)."""
    parts = []
    if details.get("family") is not None and details.get("model") is not None:
        parts.append(f"family {details['family']} model {details['model']}")
    if details.get("isa"):
        parts.append(", ".join(details["isa"]))
    name = str(details.get("model_name"))
    return f"{name} ({'; '.join(parts)})" if parts else name
