"""Table II statistics (no torch): sample std, the 'beats by more than the spread' rule, layout."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tactedge.experiment import table as table2


def _cell(method: str, setting: str, seed: int, acc: float,
          secs: float = 10.0) -> dict[str, object]:
    return {"method": method, "setting": setting, "seed": seed, "test_accuracy": acc,
            "total_seconds": secs}


def test_mean_and_sample_std_over_seeds() -> None:
    cells = [_cell("none", "80/20", s, a) for s, a in enumerate((0.40, 0.42, 0.47))]
    t = table2.aggregate(cells)
    e = t["none"]["80/20"]
    assert e["n"] == 3 and e["seeds"] == [0, 1, 2]
    assert e["mean"] == pytest.approx(43.0)
    # sample std (ddof = 1), not the population one
    assert e["std"] == pytest.approx(math.sqrt(((3.0) ** 2 + 1.0 ** 2 + 4.0 ** 2) / 2))
    assert e["study"] == 42.8
    assert t["jepa"]["80/20"]["n"] == 0 and t["jepa"]["80/20"]["mean"] is None
    one = table2.aggregate([_cell("mae", "95/5", 0, 0.3)])["mae"]["95/5"]
    assert one["n"] == 1 and one["std"] is None


def test_beats_only_with_three_seeds_and_more_than_the_spread() -> None:
    base = [_cell("none", "95/5", s, a) for s, a in enumerate((0.20, 0.22, 0.24))]
    clear = [_cell("jepa", "95/5", s, a) for s, a in enumerate((0.27, 0.28, 0.29))]
    noisy = [_cell("mae", "95/5", s, a) for s, a in enumerate((0.15, 0.35, 0.25))]
    two = [_cell("ae", "95/5", s, a) for s, a in enumerate((0.50, 0.51))]
    rows = {r["method"]: r for r in table2.compare(table2.aggregate(base + clear + noisy + two))}
    assert rows["jepa"]["delta_pp"] == pytest.approx(6.0)
    assert rows["jepa"]["beats_by_more_than_spread"] and rows["jepa"]["meets_goal"]
    assert rows["jepa"]["paired_n"] == 3 and rows["jepa"]["paired_mean_pp"] == pytest.approx(6.0)
    assert rows["mae"]["delta_pp"] == pytest.approx(3.0)
    assert not rows["mae"]["beats_by_more_than_spread"]  # 3 pp < 10 + 2 pp spread
    assert not rows["ae"]["beats_by_more_than_spread"]  # only two seeds
    assert rows["jepa"]["study_delta_pp"] == pytest.approx(27.0 - 22.2)


def test_markdown_is_laid_out_like_table_ii() -> None:
    cells = [_cell("none", "50/50", 0, 0.653), _cell("jepa", "50/50", 0, 0.7)]
    t = table2.aggregate(cells)
    md = table2.render_markdown(t, table2.compare(t), "T", ["partial"])
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    assert lines[0] == "| model | unlabelled/100 | 50/50 | 80/20 | 95/5 |"
    assert [ln.split(" | ")[0] for ln in lines[1:5]] == [
        "| no pretraining", "| JEPA", "| MAE", "| AE"]
    assert "65.3 (n=1) · 65.3" in lines[1] and "— · 78.3" in lines[1]


@pytest.mark.slow
def test_plots_are_pngs(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    cells = [_cell("none", "80/20", s, 0.4 + 0.01 * s, 5.0 + s) for s in range(3)]
    cells += [_cell("jepa", "95/5", 0, 0.3, 50.0)]
    t = table2.aggregate(cells)
    table2.plot_table(t, tmp_path / "t.png", "t")
    table2.plot_time(cells, tmp_path / "time.png", "time")
    for name in ("t.png", "time.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Cells of two machines: those off the most common one are drawn hollow, with a
    # legend line for each kind; one machine draws exactly the plot without machine_of.
    table2.plot_time(cells, tmp_path / "one.png", "time", machine_of=lambda c: "A")
    assert (tmp_path / "one.png").read_bytes() == (tmp_path / "time.png").read_bytes()
    table2.plot_time(cells, tmp_path / "two.png", "time",
                     machine_of=lambda c: "B" if c["method"] == "jepa" else "A")
    assert (tmp_path / "two.png").read_bytes() != (tmp_path / "time.png").read_bytes()
    # However many other machines there are, their legend entry stays one short line
    # (inside the axes, a list of five once covered the points).
    assert table2.hollow_label(["B"]) == "hollow: B"
    machines = [f"AMD EPYC (family 25 model {k}; AVX2), cpu, fp32" for k in range(5)]
    many = table2.hollow_label(machines)
    assert many == "hollow: 5 other machines or settings (see the report)"
