#!/usr/bin/env bash
# Installs the ac3mpc services under systemd (see docs/deployment.md):
#   binaries     ac3 ac3-plant ac3-mpc ac3-agent  -> <prefix>/usr/local/bin
#                (and ac3-bridge when built: cargo build --release --features bridge)
#   configs      configs/*.toml, *.csv, problems/ -> <prefix>/etc/ac3mpc
#   checkpoints  checkpoints/                     -> <prefix>/usr/local/share/ac3mpc/checkpoints
#   docs         docs/deployment.md               -> <prefix>/usr/local/share/doc/ac3mpc
#   units        configs/systemd/*.service/target -> <prefix>/etc/systemd/system
# then (only with the default prefix /) creates the system user ac3mpc the units run as and
# runs `systemctl daemon-reload`.
#
# Usage: configs/systemd/install.sh [--dry-run] [--bin-dir DIR] [--prefix DIR]
#   --dry-run      print what would be done, change nothing
#   --bin-dir DIR  where the built binaries are (default: <repo>/target/release)
#   --prefix DIR   install below DIR instead of / (staging, packaging, tests)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
bin_dir="${CARGO_TARGET_DIR:-$repo/target}/release"
prefix="/"
dry_run=0

usage() { sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) dry_run=1; shift ;;
        --bin-dir) [[ $# -ge 2 ]] || { echo "install.sh: error: --bin-dir needs a directory" >&2; exit 2; }
                   bin_dir="$2"; shift 2 ;;
        --prefix)  [[ $# -ge 2 ]] || { echo "install.sh: error: --prefix needs a directory" >&2; exit 2; }
                   prefix="$2"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: error: unknown argument \`$1\` (see --help)" >&2; exit 2 ;;
    esac
done

binaries=(ac3 ac3-plant ac3-mpc ac3-agent)
missing=()
for b in "${binaries[@]}"; do
    [[ -x "$bin_dir/$b" ]] || missing+=("$b")
done
if [[ ${#missing[@]} -gt 0 ]]; then
    echo "install.sh: error: built binaries missing in $bin_dir: ${missing[*]}" >&2
    echo "install.sh: build them first: cargo build --release --bins (or pass --bin-dir DIR)" >&2
    exit 1
fi

root="${prefix%/}"
dest_bin="$root/usr/local/bin"
dest_etc="$root/etc/ac3mpc"
dest_share="$root/usr/local/share/ac3mpc"
dest_doc="$root/usr/local/share/doc/ac3mpc"
dest_units="$root/etc/systemd/system"

run() {
    if [[ $dry_run -eq 1 ]]; then
        echo "would run: $*"
    else
        echo "+ $*"
        "$@"
    fi
}

run install -d "$dest_bin" "$dest_etc" "$dest_share" "$dest_doc" "$dest_units"
for b in "${binaries[@]}"; do
    run install -m 0755 "$bin_dir/$b" "$dest_bin/$b"
done
if [[ -x "$bin_dir/ac3-bridge" ]]; then
    run install -m 0755 "$bin_dir/ac3-bridge" "$dest_bin/ac3-bridge"
else
    echo "note: $bin_dir/ac3-bridge not built (cargo build --release --features bridge): ac3-bridge@.service installed without its binary"
fi
# Configs: every top-level file and the problem set; systemd/ holds the units, not configs.
for f in "$repo"/configs/*; do
    name="$(basename "$f")"
    [[ "$name" == systemd ]] && continue
    if [[ -d "$f" ]]; then
        run cp -r "$f" "$dest_etc/"
    else
        run install -m 0644 "$f" "$dest_etc/$name"
    fi
done
if [[ -d "$repo/checkpoints" ]]; then
    run cp -r "$repo/checkpoints" "$dest_share/"
fi
run install -m 0644 "$repo/docs/deployment.md" "$dest_doc/deployment.md"
for u in "$here"/*.service "$here"/*.target; do
    run install -m 0644 "$u" "$dest_units/$(basename "$u")"
done

if [[ "$root" == "" ]]; then
    # The units run as this system user (no login, no home); clients run as it too.
    if ! getent passwd ac3mpc >/dev/null; then
        run useradd --system --no-create-home --home-dir /nonexistent \
            --shell /usr/sbin/nologin --user-group ac3mpc
    fi
    run systemctl daemon-reload
else
    echo "below $prefix, not the live system: user ac3mpc and systemctl daemon-reload skipped"
fi
if [[ $dry_run -eq 1 ]]; then
    echo "dry run: nothing was changed"
else
    echo "installed; start an instance with: systemctl start ac3@bench.target"
fi
