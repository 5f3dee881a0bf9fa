from __future__ import annotations

from pathlib import Path

from tactedge.machine import cpu_model


def test_cpu_model_reads_the_first_model_name(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Skin CPU 9000\n\nprocessor\t: 1\n"
                    "model name\t: Other\n")
    assert cpu_model(info) == "Skin CPU 9000"


def test_cpu_model_without_cpuinfo_still_names_something(tmp_path: Path) -> None:
    name = cpu_model(tmp_path / "absent")
    assert name and name != "Skin CPU 9000"


def test_cpu_label_names_family_model_and_the_isa_that_matters(tmp_path: Path) -> None:
    from tactedge.machine import cpu_details, cpu_label

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n"
                    "flags\t\t: fpu sse2 avx avx2 fma\n\nprocessor\t: 1\ncpu family\t: 6\n"
                    "model\t\t: 143\nflags\t\t: avx2 avx512f avx512_vnni amx_tile\n")
    assert cpu_label(info) == "AMD EPYC (family 25 model 1; AVX2)"
    assert cpu_details(info)["isa"] == ["AVX2"]  # the first processor's flags only
    info.write_text("model name\t: Xeon\nflags\t: avx2 avx512f avx512_vnni avx512_bf16 "
                    "amx_tile\n")
    assert cpu_label(info) == "Xeon (AMX, AVX-512 BF16, AVX-512 VNNI, AVX-512, AVX2)"
    assert cpu_label(tmp_path / "absent") == cpu_model(tmp_path / "absent")
