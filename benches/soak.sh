#!/usr/bin/env bash
# The 10-minute soak benchmark: builds the release binaries, runs `ac3 soak` for 600 s of
# realtime episodes on the three services and prints its JSON report on stdout (RSS per
# service after the warm-up, at the end, growth and maximum; steps, episodes, deadline misses,
# fallbacks, rejected messages, e2e latency). See docs/deployment.md, "Soak".
#
#   benches/soak.sh                                   # 600 s, T3_V, AC3MPC, RSS CSV in runs/soak-10min.csv
#   benches/soak.sh --controller mpc --warmup-s 120   # further arguments go to `ac3 soak`
#
# Environment: SOAK_DURATION_S (default 600), SOAK_OUT (the CSV, default runs/soak-10min.csv),
# CARGO_TARGET_DIR (where the binaries are built). Exit code: that of `ac3 soak` (0 passed,
# 1 RSS growth over the limit, a deadline miss or an incomplete episode, 2 bad arguments).
set -euo pipefail

cd "$(dirname "$0")/.."
duration_s="${SOAK_DURATION_S:-600}"
out="${SOAK_OUT:-runs/soak-10min.csv}"
target="${CARGO_TARGET_DIR:-target}"

cargo build --release --bins >&2
mkdir -p "$(dirname "$out")"
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-1}"
exec "$target/release/ac3" soak --duration-s "$duration_s" --json --out "$out" "$@"
