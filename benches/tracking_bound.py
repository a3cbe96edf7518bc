#!/usr/bin/env python3
"""A bound on δV_rms for the evaluation scenarios (full-throttle start, then perfect tracking).

Every scenario starts from rest against a reference of 4 m/s (varying) or 8 m/s (constant), and
no controller can accelerate faster than full throttle. The bound assumes the best a controller
can do after that: full throttle (u = 1, `ac3 sim`) until the speed meets the reference at the
vehicle's distance, then perfect tracking to the end of the course. Its δV_rms is
sqrt(S_start / N), with S_start the squared speed errors of the full-throttle start and N the
control steps of the whole course (the start's, plus the remaining distance driven at the
reference speed). δV_rms is a mean over control steps, so a controller that lags behind the
reference on purpose (more steps for the same start) can go slightly below it on the constant
scenarios; see docs/controllers.md for how much.

Usage (after `ac3 eval`, which writes the traces):

    python3 benches/tracking_bound.py [--ac3 target/release/ac3] [--traces runs/eval/traces]

Stdlib only. Prints, per deformable scenario, the bound and each controller's δV_rms, then the
averages and each controller's mean relative to the bound.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import math
import os
import subprocess
import sys
import tempfile

CONTROLLERS = ("mpc", "ac", "ac2mpc", "ac3mpc")
DEFORMABLE = ("T1_C", "T1_V", "T2_C", "T2_V", "T3_C", "T3_V")
TS_S = 0.1


def read_trace(path: str) -> list[dict[str, float]]:
    """One `ac3 eval` or `ac3 sim` CSV trace as rows of floats (an empty cell, such as the
    `d_hat` of a controller without the disturbance observer, reads as NaN)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            return [
                {k: float(v) if v != "" else math.nan for k, v in row.items()}
                for row in csv.DictReader(fh)
            ]
    except OSError as e:
        sys.exit(f"tracking_bound.py: error: {path}: {e.strerror} (run `ac3 eval` first?)")


def reference_of(trace: list[dict[str, float]]):
    """The reference speed as a function of distance, interpolated from a controller's trace
    (`ref_speed_mps` is the reference at the vehicle's distance, sampled every control step)."""
    d = [r["distance_m"] for r in trace]
    v = [r["ref_speed_mps"] for r in trace]

    def at(x: float) -> float:
        i = bisect.bisect_left(d, x)
        if i <= 0:
            return v[0]
        if i >= len(d):
            return v[-1]
        return v[i - 1] + (v[i] - v[i - 1]) * (x - d[i - 1]) / (d[i] - d[i - 1])

    return at


def full_throttle(ac3: str, terrain: str) -> list[dict[str, float]]:
    """`ac3 sim` at u = 1 from rest on `terrain`, one row per control step."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, f"full_{terrain}.csv")
        cmd = [ac3, "sim", "--terrain", terrain, "--command", "1.0", "--duration-s", "10", "--csv", out]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            sys.exit(f"tracking_bound.py: error: {' '.join(cmd)} exited {done.returncode}: {done.stderr.strip()}")
        return read_trace(out)[1:]  # the first row is the initial state


def bound(start: list[dict[str, float]], ref, course_m: float) -> float:
    """δV_rms of full throttle until the reference is met, then perfect tracking."""
    squared, steps, met_at = 0.0, 0, None
    for row in start:
        v, d = row["speed_mps"], row["distance_m"]
        if v >= ref(d):
            met_at = d
            break
        squared += (v - ref(d)) ** 2
        steps += 1
    if met_at is None:
        sys.exit("tracking_bound.py: error: full throttle never met the reference within 10 s")
    seconds, x, dx = 0.0, met_at, 0.01
    while x < course_m:
        seconds += dx / ref(x)
        x += dx
    return math.sqrt(squared / (steps + seconds / TS_S))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ac3", default="target/release/ac3", help="the ac3 binary (for `ac3 sim`)")
    ap.add_argument("--traces", default="runs/eval/traces", help="the traces directory of `ac3 eval`")
    ap.add_argument("--course-m", type=float, default=200.0, help="course length of the scenarios (m)")
    args = ap.parse_args()

    starts: dict[str, list[dict[str, float]]] = {}
    bounds: dict[str, float] = {}
    measured: dict[str, dict[str, float]] = {}
    print(f"{'scenario':<9}{'bound':>9}" + "".join(f"{c:>9}" for c in CONTROLLERS))
    for sc in DEFORMABLE:
        terrain = sc.split("_")[0]
        if terrain not in starts:
            starts[terrain] = full_throttle(args.ac3, terrain)
        traces = {c: read_trace(os.path.join(args.traces, f"{sc}_{c}.csv")) for c in CONTROLLERS}
        measured[sc] = {
            c: math.sqrt(sum((r["speed_mps"] - r["ref_speed_mps"]) ** 2 for r in t) / len(t))
            for c, t in traces.items()
        }
        bounds[sc] = bound(starts[terrain], reference_of(traces["ac"]), args.course_m)
        print(f"{sc:<9}{bounds[sc]:>9.4f}" + "".join(f"{measured[sc][c]:>9.4f}" for c in CONTROLLERS))
    mean_bound = sum(bounds.values()) / len(bounds)
    means = {c: sum(m[c] for m in measured.values()) / len(measured) for c in CONTROLLERS}
    print(f"{'mean':<9}{mean_bound:>9.4f}" + "".join(f"{means[c]:>9.4f}" for c in CONTROLLERS))
    print("bound / controller mean: " + ", ".join(f"{c} {mean_bound / means[c]:.3f}" for c in CONTROLLERS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
