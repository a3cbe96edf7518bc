#!/usr/bin/env bash
# Runs every cargo-fuzz target of fuzz/ for a bounded time (see docs/fuzzing.md).
#
# Usage: benches/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]
#   SECONDS_PER_TARGET  libFuzzer's -max_total_time per target (default 60)
#   TARGET...           a subset of `cargo fuzz list` (default: all of them)
# Needs cargo-fuzz (`cargo install cargo-fuzz`, from crates.io). By default the targets run on
# the stable toolchain with RUSTC_BOOTSTRAP=1 (cargo-fuzz's coverage instrumentation is passed
# as -Z options, which only a nightly compiler accepts otherwise) and no sanitizer (`-s none`:
# stable ships no sanitizer runtime; the targets are safe Rust, so a panic, an abort or a
# libFuzzer limit is what is caught). FUZZ_TOOLCHAIN=nightly runs them under AddressSanitizer on
# an installed nightly toolchain instead.
# Exit status: 0 when no target found a crash, 1 otherwise, 2 on a usage or setup error.
# Crashes are kept under fuzz/artifacts/<target>/, the corpus under fuzz/corpus/<target>/.
set -uo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
seconds="${1:-60}"
shift || true
if ! [[ "$seconds" =~ ^[1-9][0-9]*$ ]]; then
    echo "fuzz.sh: error: SECONDS_PER_TARGET must be a positive integer, got \`$seconds\`" >&2
    exit 2
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "fuzz.sh: error: cargo-fuzz is needed: cargo install cargo-fuzz" >&2
    exit 2
fi
case "${FUZZ_TOOLCHAIN:-stable}" in
    nightly)
        fuzz=(cargo +nightly fuzz)
        run_opts=()
        echo "fuzz.sh: nightly toolchain, AddressSanitizer"
        ;;
    stable)
        fuzz=(cargo fuzz)
        run_opts=(-s none)
        export RUSTC_BOOTSTRAP=1
        echo "fuzz.sh: $(rustc --version), RUSTC_BOOTSTRAP=1, no sanitizer"
        ;;
    *)
        echo "fuzz.sh: error: FUZZ_TOOLCHAIN must be stable or nightly, got \`$FUZZ_TOOLCHAIN\`" >&2
        exit 2
        ;;
esac
cd "$repo/fuzz" || exit 2
mapfile -t all < <("${fuzz[@]}" list)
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
    if ! "${fuzz[@]}" run "${run_opts[@]}" "$t" -- -max_total_time="$seconds" \
            -rss_limit_mb=4096 -print_final_stats=1; then
        failed+=("$t")
    fi
done
if [[ ${#failed[@]} -gt 0 ]]; then
    echo "fuzz.sh: crashes in: ${failed[*]} (see fuzz/artifacts/)" >&2
    exit 1
fi
echo "fuzz.sh: ${#targets[@]} targets, ${seconds} s each, no crash"
