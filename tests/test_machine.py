from __future__ import annotations

from pathlib import Path

from tactedge._machine import cpu_model


def test_cpu_model_reads_the_first_model_name(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Skin CPU 9000\n\nprocessor\t: 1\n"
                    "model name\t: Other\n")
    assert cpu_model(info) == "Skin CPU 9000"


def test_cpu_model_without_cpuinfo_still_names_something(tmp_path: Path) -> None:
    name = cpu_model(tmp_path / "absent")
    assert name and name != "Skin CPU 9000"
