#!/usr/bin/env bash
# The instructions each cheap step executes (valgrind's cachegrind, every thread, the kernel
# not counted), per build: each build makes its own catalogue of the manifest's frames, then
# ingest, sun and weather (Dark Sky cache) run in turn on it, as bench/steps_alternate.sh
# runs them. A build's count varies by well under 1 % from run to run where its wall time on
# a shared machine drifts by half, so a change of a few per cent shows in one run of each;
# it is not time (cache misses, stalls and system calls are not in it): measure time as
# well, with bench/steps_alternate.sh. Under cachegrind a step runs some 50x slower.
#
#   python3 bench/foundation.py --frames 200000 && python3 bench/weather.py --rounds 1
#   bench/instructions.sh [--out bench/out] bench/out/manifest-200000.csv /tmp/drivemeta-old target/release/drivemeta
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
if [ "${1:-}" = --out ]; then
    out=$2
    shift 2
fi
command -v valgrind >/dev/null || { echo "valgrind is needed (Debian: apt-get install valgrind)" >&2; exit 1; }
manifest=$(realpath "$1")
shift
config=$(realpath "$out"/weather-bench.toml)
catalogue=$(realpath -m "$out"/instructions.sqlite)
counts=$(mktemp -d)
trap 'rm -rf "$counts"' EXIT
remove() { rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked; }
# The instructions of one command, in millions.
counted() {
    valgrind --tool=cachegrind --cache-sim=no --cachegrind-out-file="$counts/out" "$@" 2>&1 >/dev/null |
        awk '/I *refs:/ { gsub(",", "", $NF); printf "%.0f", $NF / 1e6 }'
}
frames=$(($(wc -l <"$manifest") - 1))
echo "instructions (millions; per frame in brackets), $frames frames"
for build in "$@"; do
    remove
    base=("$build" --catalogue "$catalogue" --progress none --quiet)
    # The steps run as a nightly job's do; each command's count includes its start-up (the
    # weather step's includes loading the Dark Sky cache).
    line="$build:"
    for step in ingest sun weather; do
        case $step in
        ingest) command=("${base[@]}" ingest "$manifest") ;;
        sun) command=("${base[@]}" run --stages sun) ;;
        weather) command=("${base[@]}" run --stages weather --config "$config") ;;
        esac
        millions=$(counted "${command[@]}")
        line+=" $step $millions ($((millions * 1000000 / frames)))"
    done
    echo "$line"
done
remove
