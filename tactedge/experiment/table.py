"""The study's Table II from finished experiment cells: statistics, tables, plots (no torch).

A *cell* is one ``(method, setting, seed)`` of the grid that
:mod:`tactedge.experiment.grid` runs; its JSON record holds the test accuracy
and the cost of pretraining and fine-tuning. This module only reads records:

* :func:`aggregate` — per ``(method, setting)``: mean and **sample** standard
  deviation (ddof = 1) of the test accuracy over seeds, and ``n``;
* :func:`compare` — each pretraining method against no pretraining, setting by
  setting, on the seeds both have (the same seed draws the same split and the
  same fixed test set, so the comparison is paired). A method **beats no
  pretraining by more than the spread** when ``n >= 3`` on both sides and the
  difference of the means exceeds the sum of the two standard deviations
  (``Δ > s_method + s_none``); the paired mean and sample std of the per-seed
  differences are reported beside it;
* :func:`render_markdown`, :func:`plot_table`, :func:`plot_time` — Table II's
  layout (rows methods, columns settings) with the study's numbers beside,
  grouped bars with error bars, accuracy against total training time.
"""

from __future__ import annotations

import io
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tactedge._atomic import atomic_write_bytes
from tactedge.errors import require

__all__ = [
    "METHODS",
    "METHOD_LABELS",
    "SETTINGS",
    "STUDY",
    "aggregate",
    "compare",
    "hollow_label",
    "plot_table",
    "plot_time",
    "render_markdown",
]

METHODS = ("none", "jepa", "mae", "ae")
METHOD_LABELS = {"none": "no pretraining", "jepa": "JEPA", "mae": "MAE", "ae": "AE"}
# setting -> what it means: pretraining data / downstream (labelled) data
SETTINGS = ("unlabelled/100", "50/50", "80/20", "95/5")

# The study's Table II, accuracy % (shared/paper-notes.md).
STUDY: dict[str, dict[str, float]] = {
    "none": {"unlabelled/100": 78.3, "50/50": 65.3, "80/20": 42.8, "95/5": 22.2},
    "jepa": {"unlabelled/100": 81.1, "50/50": 70.0, "80/20": 48.0, "95/5": 27.0},
    "mae": {"unlabelled/100": 82.2, "50/50": 73.6, "80/20": 50.0, "95/5": 23.3},
    "ae": {"unlabelled/100": 81.1, "50/50": 63.9, "80/20": 35.0, "95/5": 20.0},
}

GOAL_PP = 3.0  # the goal: beat no pretraining by >= 3 pp (and more than the spread)
MIN_SEEDS = 3


def _mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    m = sum(values) / len(values)
    if len(values) < 2:
        return m, None
    var = sum((v - m) ** 2 for v in values) / (len(values) - 1)
    return m, math.sqrt(var)


def aggregate(cells: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{method: {setting: {mean, std, n, seeds, accuracies, study, ...}}}`` in percent."""
    acc: dict[tuple[str, str], dict[int, float]] = {}
    cost: dict[tuple[str, str], list[float]] = {}
    for c in cells:
        key = (str(c["method"]), str(c["setting"]))
        acc.setdefault(key, {})[int(c["seed"])] = 100.0 * float(c["test_accuracy"])
        cost.setdefault(key, []).append(float(c["total_seconds"]))
    out: dict[str, dict[str, dict[str, Any]]] = {}
    methods = [m for m in METHODS] + sorted({m for m, _ in acc} - set(METHODS))
    for m in methods:
        row: dict[str, dict[str, Any]] = {}
        for s in SETTINGS:
            by_seed = acc.get((m, s), {})
            seeds = sorted(by_seed)
            vals = [by_seed[k] for k in seeds]
            mean, std = _mean_std(vals)
            secs = cost.get((m, s), [])
            row[s] = {
                "mean": mean, "std": std, "n": len(vals), "seeds": seeds,
                "accuracies": vals, "study": STUDY.get(m, {}).get(s),
                "mean_total_seconds": (sum(secs) / len(secs)) if secs else None,
            }
        out[m] = row
    return out


def compare(table: Mapping[str, Mapping[str, Mapping[str, Any]]],
            baseline: str = "none") -> list[dict[str, Any]]:
    """Every method against ``baseline`` per setting (see the module docstring for the rule)."""
    rows: list[dict[str, Any]] = []
    base = table.get(baseline, {})
    for m, row in table.items():
        if m == baseline:
            continue
        for s in SETTINGS:
            a, b = row.get(s), base.get(s)
            if not a or not b or not a["n"] or not b["n"]:
                continue
            delta = a["mean"] - b["mean"]
            spread = None if a["std"] is None or b["std"] is None else a["std"] + b["std"]
            enough = a["n"] >= MIN_SEEDS and b["n"] >= MIN_SEEDS
            pa = dict(zip(a["seeds"], a["accuracies"], strict=True))
            pb = dict(zip(b["seeds"], b["accuracies"], strict=True))
            paired = [pa[k] - pb[k] for k in sorted(set(pa) & set(pb))]
            pm, ps = _mean_std(paired)
            rows.append({
                "method": m, "setting": s, "delta_pp": delta, "spread_pp": spread,
                "n_method": a["n"], "n_baseline": b["n"],
                "beats_by_more_than_spread": bool(enough and spread is not None
                                                  and delta > spread),
                "meets_goal": bool(enough and spread is not None and delta >= GOAL_PP
                                   and delta > spread),
                "paired_n": len(paired), "paired_mean_pp": pm, "paired_std_pp": ps,
                "study_delta_pp": (STUDY.get(m, {}).get(s, math.nan)
                                   - STUDY.get(baseline, {}).get(s, math.nan)),
            })
    return rows


def _fmt(entry: Mapping[str, Any]) -> str:
    if not entry["n"]:
        return "—"
    std = "" if entry["std"] is None else f" ± {entry['std']:.1f}"
    return f"{entry['mean']:.1f}{std} (n={entry['n']})"


def render_markdown(table: Mapping[str, Mapping[str, Mapping[str, Any]]],
                    comparisons: Sequence[Mapping[str, Any]], title: str,
                    notes: Sequence[str] = ()) -> str:
    """Table II's layout: rows methods, columns settings, ``ours (n) · study``."""
    lines = [f"# {title}", ""]
    lines += [f"{n}" for n in notes]
    if notes:
        lines.append("")
    lines.append("Test accuracy %, mean ± sample std over seeds (n = seeds); the study's "
                 "Table II value after the `·`.")
    lines.append("")
    lines.append("| model | " + " | ".join(SETTINGS) + " |")
    lines.append("|---|" + "---|" * len(SETTINGS))
    for m, row in table.items():
        cells = []
        for s in SETTINGS:
            e = row[s]
            study = "" if e["study"] is None else f" · {e['study']:.1f}"
            cells.append(_fmt(e) + study)
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    if comparisons:
        lines += ["", "Against no pretraining (Δ = difference of means, pp; *beats* = "
                  f"n ≥ {MIN_SEEDS} on both sides and Δ > s_method + s_none; paired = mean ± "
                  "std of the per-seed differences on the same splits):", "",
                  "| method | setting | Δ pp | s + s | beats | paired Δ | study Δ |",
                  "|---|---|---|---|---|---|---|"]
        for c in comparisons:
            ps = "" if c["paired_std_pp"] is None else f" ± {c['paired_std_pp']:.1f}"
            pm = "—" if c["paired_mean_pp"] is None else f"{c['paired_mean_pp']:+.1f}{ps}"
            lines.append(
                f"| {METHOD_LABELS.get(c['method'], c['method'])} | {c['setting']} | "
                f"{c['delta_pp']:+.1f} | "
                f"{'—' if c['spread_pp'] is None else format(c['spread_pp'], '.1f')} | "
                f"{'yes' if c['beats_by_more_than_spread'] else 'no'} | "
                f"{pm} (n={c['paired_n']}) | {c['study_delta_pp']:+.1f} |"
            )
    return "\n".join(lines) + "\n"


def _figure_bytes(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    return buf.getvalue()


def _pyplot() -> Any:
    require("matplotlib", "plot", "the Table II plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_table(table: Mapping[str, Mapping[str, Mapping[str, Any]]], path: Path,
               title: str) -> None:
    """Grouped bars (settings × methods) with ±1 std error bars; the study's values as ticks."""
    plt = _pyplot()
    methods = list(table)
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(8.0, 4.2))
    try:
        for j, m in enumerate(methods):
            xs, ys, es, study_x, study_y = [], [], [], [], []
            for i, s in enumerate(SETTINGS):
                e = table[m][s]
                x = i - 0.4 + width * (j + 0.5)
                if e["n"]:
                    xs.append(x)
                    ys.append(e["mean"])
                    es.append(e["std"] or 0.0)
                if e["study"] is not None:
                    study_x.append(x)
                    study_y.append(e["study"])
            ax.bar(xs, ys, width * 0.9, yerr=es, capsize=3, label=METHOD_LABELS.get(m, m),
                   color=f"C{j}")
            ax.scatter(study_x, study_y, marker="_", s=260, color="black", zorder=3,
                       label="study (Table II)" if j == 0 else None)
        ax.set_xticks(range(len(SETTINGS)), labels=list(SETTINGS))
        ax.set_xlabel("setting (pretraining / downstream)")
        ax.set_ylabel("test accuracy %")
        ax.set_title(title)
        ax.legend(fontsize=8, ncols=3)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        data = _figure_bytes(fig)
    finally:
        plt.close(fig)
    atomic_write_bytes(Path(path), data)


def _short(machine: str, width: int = 48) -> str:
    return machine if len(machine) <= width else machine[: width - 1] + "…"


def hollow_label(others: Sequence[str]) -> str:
    """The legend line of the cells off the most common machine: one short line whatever
    their number (the report's hardware line lists them all)."""
    if len(others) == 1:
        return f"hollow: {_short(others[0])}"
    return f"hollow: {len(others)} other machines or settings (see the report)"


def plot_time(cells: Sequence[Mapping[str, Any]], path: Path, title: str,
              machine_of: Callable[[Mapping[str, Any]], str] | None = None) -> None:
    """Test accuracy against total training time (pretraining + fine-tuning), one colour
    per method, one marker per setting. ``machine_of`` names the machine of a cell: where
    the cells ran on more than one, those off the most common machine are drawn hollow
    (their seconds are another CPU's, and do not compare)."""
    plt = _pyplot()
    markers = dict(zip(SETTINGS, ("o", "s", "^", "D"), strict=True))
    methods = [m for m in METHODS if any(c["method"] == m for c in cells)]
    where = [machine_of(c) for c in cells] if machine_of else ["" for _ in cells]
    counts = Counter(where).most_common()
    main = counts[0][0] if counts else ""
    fig, ax = plt.subplots(figsize=(9.0, 4.2))
    try:
        for j, m in enumerate(methods):
            for s in SETTINGS:
                for hollow in (False, True):
                    pts = [c for c, w in zip(cells, where, strict=True)
                           if c["method"] == m and c["setting"] == s and (w != main) == hollow]
                    if not pts:
                        continue
                    ax.scatter([c["total_seconds"] for c in pts],
                               [100.0 * c["test_accuracy"] for c in pts],
                               marker=markers[s], s=30, alpha=0.8, edgecolors=f"C{j}",
                               facecolors="none" if hollow else f"C{j}")
            ax.scatter([], [], color=f"C{j}", marker="o", label=METHOD_LABELS.get(m, m))
        for s, mk in markers.items():
            ax.scatter([], [], color="gray", marker=mk, label=s)
        if len(counts) > 1:
            ax.scatter([], [], color="gray", marker="o", label=f"filled: {_short(main)}")
            ax.scatter([], [], facecolors="none", edgecolors="gray", marker="o",
                       label=hollow_label([w for w, _ in counts[1:]]))
        ax.set_xscale("log")
        ax.set_xlabel("total training time, s (pretraining + fine-tuning, wall-clock)")
        ax.set_ylabel("test accuracy %")
        ax.set_title(title)
        # beside the axes: inside, a long machine label covered the points
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        data = _figure_bytes(fig)
    finally:
        plt.close(fig)
    atomic_write_bytes(Path(path), data)
