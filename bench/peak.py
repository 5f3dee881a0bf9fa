"""``tactedge bench peak``: the machine's measured multiply-accumulate peak
(:mod:`tactedge.machine.peak`), printed or as JSON."""

from __future__ import annotations

import argparse
import json
import sys

from tactedge.machine.peak import MeasuredPeak, measure_peak

__all__ = ["print_peak", "run"]


def print_peak(peak: MeasuredPeak) -> None:
    print(f"peak on one core, {peak.cpu}; {peak.cores} cores available")
    print(f"{'kernel':<34} {'prec':>5} {'best GMAC/s':>12} {'median':>8}")
    for k in peak.kernels:
        print(f"{k.kernel:<34} {k.precision:>5} {k.best_gmacs:>12.1f} {k.median_gmacs:>8.1f}")
    print(f"peak: fp32 {peak.fp32_gmacs:.1f} GMAC/s ({peak.fp32_kernel}), int8 "
          f"{peak.int8_gmacs:.1f} GMAC/s ({peak.int8_kernel}); best of "
          f"{peak.kernels[0].runs} runs each, {peak.seconds:.1f} s")
    print("load average (1/5/15 min) before {} after {} (a loaded machine measures low)".format(
        "/".join(f"{v:.2f}" for v in peak.loadavg_before),
        "/".join(f"{v:.2f}" for v in peak.loadavg_after)))


def run(args: argparse.Namespace) -> int:
    repeats = args.repeats if args.repeats is not None else 21
    peak = measure_peak(repeats=repeats)
    if args.json:
        json.dump(peak.to_dict(), sys.stdout, indent=2)
        print()
    else:
        print_peak(peak)
    return 0
