#!/usr/bin/env bash
# Runs every cargo-fuzz target of fuzz/ for a bounded time (see docs/fuzzing.md).
#
# Usage: benches/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]
#   SECONDS_PER_TARGET  libFuzzer's -max_total_time per target (default 60)
#   TARGET...           a subset of `cargo fuzz list` (default: all of them)
# Needs a nightly toolchain and cargo-fuzz (`rustup toolchain install nightly`,
# `cargo install cargo-fuzz`). Exit status: 0 when no target found a crash, 1 otherwise, 2 on a
# usage or setup error. Crashes are kept under fuzz/artifacts/<target>/.
set -uo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
seconds="${1:-60}"
shift || true
if ! [[ "$seconds" =~ ^[1-9][0-9]*$ ]]; then
    echo "fuzz.sh: error: SECONDS_PER_TARGET must be a positive integer, got \`$seconds\`" >&2
    exit 2
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    echo "fuzz.sh: error: cargo-fuzz on a nightly toolchain is needed:" >&2
    echo "  rustup toolchain install nightly && cargo install cargo-fuzz" >&2
    exit 2
fi
cd "$repo/fuzz" || exit 2
mapfile -t all < <(cargo +nightly fuzz list)
targets=("$@")
[[ ${#targets[@]} -gt 0 ]] || targets=("${all[@]}")
failed=()
for t in "${targets[@]}"; do
    if ! printf '%s\n' "${all[@]}" | grep -qx "$t"; then
        echo "fuzz.sh: error: unknown target \`$t\`; known: ${all[*]}" >&2
        exit 2
    fi
    echo "== $t: ${seconds} s (load: $(cut -d' ' -f1-3 /proc/loadavg))"
    # The checkpoint target builds a real checkpoint at start-up: more memory.
    if ! cargo +nightly fuzz run "$t" -- -max_total_time="$seconds" -rss_limit_mb=4096 \
            -print_final_stats=1; then
        failed+=("$t")
    fi
done
if [[ ${#failed[@]} -gt 0 ]]; then
    echo "fuzz.sh: crashes in: ${failed[*]} (see fuzz/artifacts/)" >&2
    exit 1
fi
echo "fuzz.sh: ${#targets[@]} targets, ${seconds} s each, no crash"
