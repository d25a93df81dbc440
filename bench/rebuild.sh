#!/usr/bin/env bash
# What an edit costs to rebuild: `cargo build` and `cargo test --no-run` after a function is
# appended to each file named (default: a stage and a pure module), the dependencies already
# built, in the dev profile with its incremental cache. Each file is restored afterwards.
#
#   bench/rebuild.sh [FILE ...]
set -euo pipefail
cd "$(dirname "$0")/.."
files=("$@")
[ ${#files[@]} -gt 0 ] || files=(src/stage/sun.rs src/solar.rs)
seconds() {
    local start
    start=$(date +%s.%N)
    "$@" >/dev/null 2>&1
    echo "$(date +%s.%N) - $start" | bc
}
cargo build --offline >/dev/null 2>&1
cargo test --offline --no-run >/dev/null 2>&1
echo "| edited | cargo build | cargo test --no-run |"
echo "|---|---:|---:|"
for file in "${files[@]}"; do
    backup=$(mktemp)
    cp "$file" "$backup"
    trap 'cp "$backup" "$file"' EXIT
    echo "pub fn rebuild_probe() {}" >>"$file"
    build=$(seconds cargo build --offline)
    tests=$(seconds cargo test --offline --no-run)
    cp "$backup" "$file"
    trap - EXIT
    rm -f "$backup"
    # Back to the build as it was, so that the next file's edit is timed alone.
    cargo build --offline >/dev/null 2>&1
    cargo test --offline --no-run >/dev/null 2>&1
    printf '| `%s` | %.1f s | %.1f s |\n' "$file" "$build" "$tests"
done
