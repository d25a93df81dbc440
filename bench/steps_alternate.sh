#!/usr/bin/env bash
# Two builds' cheap steps as bench/city.py runs them: each round a fresh catalogue per build,
# ingest, sun and weather (Dark Sky cache) in turn on it, so that each step finds the file as
# the step before left it; the order swapped each round. Unlike bench/alternate.sh, each
# build makes its own catalogue, so builds of different schemas can be compared.
#
#   python3 bench/foundation.py && python3 bench/weather.py --rounds 1
#   bench/steps_alternate.sh ROUNDS /tmp/drivemeta-old /tmp/drivemeta-new
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=$1 old=$2 new=$3
manifest=$(realpath bench/out/manifest-1000000.csv)
config=$(realpath bench/out/weather-bench.toml)
catalogue=$(realpath -m bench/out/steps-alternate.sqlite)
timed() { { /usr/bin/time -f "%e" "$@" >/dev/null; } 2>&1 | tail -1; }
for r in $(seq "$rounds"); do
    if [ $((r % 2)) -eq 1 ]; then order="$old $new"; else order="$new $old"; fi
    for build in $order; do
        rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked
        sync
        base=("$build" --catalogue "$catalogue" --progress none --quiet)
        ingest=$(timed "${base[@]}" ingest "$manifest")
        sun=$(timed "${base[@]}" run --stages sun)
        weather=$(timed "${base[@]}" run --stages weather --config "$config")
        echo "$build round $r: ingest $ingest s, sun $sun s, weather $weather s"
    done
done
rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked
