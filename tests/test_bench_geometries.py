"""``tactedge bench geometries``: the spec parser, and one tiny sweep end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tactedge.bench.geometries import Geometry, parse_geometries
from tactedge.errors import ConfigError


def test_parse_geometries_reads_rows_cols_and_steps() -> None:
    gs = parse_geometries("4x4/1000, 6x10/75,6x10/75/r64")
    assert gs == [Geometry(4, 4, 1000), Geometry(6, 10, 75), Geometry(6, 10, 75, 64)]
    assert [g.taxels for g in gs] == [16, 60, 60] and gs[1].name == "6x10/75"
    assert gs[2].name == "6x10/75/r64"


@pytest.mark.parametrize("spec", ["4x4", "4x4/", "4*4/100", "0x4/100", "4x4/8", "64x64/100",
                                  "4x4/100,4x4/100", "4x4/100/r0", "4x4/100/r512",
                                  "4x4/100/64", "4x4/100/r64,4x4/100/r64"])
def test_parse_geometries_refuses_what_it_cannot_build(spec: str) -> None:
    with pytest.raises(ConfigError, match="--geometries"):
        parse_geometries(spec)


@pytest.mark.slow
def test_sweep_times_every_form_and_reports_ratios_of_its_own_timings(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = subprocess.run(
        [sys.executable, "-m", "tactedge", "bench", "geometries", "--geometries",
         "3x3/64,2x5/48,2x5/48/r8", "--sweeps", "12", "--repeats", "3", "--work", str(tmp_path),
         "--json"], stdout=subprocess.PIPE, text=True, check=True).stdout
    doc = json.loads(out)
    assert [s["geometry"] for s in doc["geometries"]] == ["3x3/64", "2x5/48", "2x5/48/r8"]
    for s in doc["geometries"]:
        assert set(s["variants"]) == {"ORT fp32 conv2d", "torch eager fp32",
                                      "ORT fp32 taxel-major", "ORT int8 conv2d",
                                      "ORT int8 taxel-major", "bundle"}
        p50 = s["p50_ms_1t"]
        assert s["bundle_vs_ort_fp32"] == pytest.approx(p50["ORT fp32 conv2d"] / p50["bundle"],
                                                        abs=0.01)
        assert s["form"] == s["form_choice"]["chosen"] in ("conv2d", "taxel-major")
        b = s["variants"]["bundle"]
        assert s["bundle_vs_floor_1t"] == b["vs_floor"]["1t"] and b["macs"] > 0
        # the bundle's accuracy is scored on the run's own test windows, beside fp32's
        assert s["accuracy_loss_pp"] == pytest.approx(
            100 * (s["accuracy_fp32"] - s["accuracy_bundle"]), abs=0.01)
        shape, _, rank = s["geometry"].partition("/r")
        assert s["size_bytes"] == (tmp_path / f"{shape.replace('/', '-')}-n12" / (
            f"bundle-r{rank}.onnx" if rank else "bundle.onnx")).stat().st_size
    # the low-rank head (2x5: 1280 -> 8 -> 512 against 1280 -> 512) is the smaller bundle
    size = {s["geometry"]: s["size_bytes"] for s in doc["geometries"]}
    assert size["2x5/48/r8"] < size["2x5/48"] - 1280 * 512 // 2
    # a second sweep in the same folder reuses the corpora, runs and bundles: it only times
    again = subprocess.run(
        [sys.executable, "-m", "tactedge", "bench", "geometries", "--geometries", "3x3/64",
         "--sweeps", "12", "--repeats", "3", "--work", str(tmp_path)],
        capture_output=True, text=True, check=True)
    assert "+ tactedge" not in again.stderr and "3x3/64" in again.stdout
