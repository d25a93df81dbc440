#!/usr/bin/env bash
# Builds' cheap steps as bench/city.py runs them: each round a fresh catalogue per build,
# ingest, sun and weather (Dark Sky cache) in turn on it, so that each step finds the file as
# the step before left it; the builds' order rotated each round (for two: swapped). Prints
# each step's wall and CPU time (user + system). Unlike bench/alternate.sh, each build makes
# its own catalogue, so builds of different schemas can be compared.
#
#   python3 bench/foundation.py && python3 bench/weather.py --rounds 1
#   bench/steps_alternate.sh ROUNDS /tmp/drivemeta-old /tmp/drivemeta-new [MORE BUILDS...]
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=$1
shift
builds=("$@")
manifest=$(realpath bench/out/manifest-1000000.csv)
config=$(realpath bench/out/weather-bench.toml)
catalogue=$(realpath -m bench/out/steps-alternate.sqlite)
remove() { rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked; }
# "WALL s (CPU C s)" for one command.
timed() {
    { /usr/bin/time -f "%e %U %S" "$@" >/dev/null; } 2>&1 | tail -1 |
        awk '{ printf "%s s (CPU %.2f s)", $1, $2 + $3 }'
}
for r in $(seq "$rounds"); do
    for i in "${!builds[@]}"; do
        build=${builds[$(((i + r - 1) % ${#builds[@]}))]}
        remove
        sync
        base=("$build" --catalogue "$catalogue" --progress none --quiet)
        ingest=$(timed "${base[@]}" ingest "$manifest")
        sun=$(timed "${base[@]}" run --stages sun)
        weather=$(timed "${base[@]}" run --stages weather --config "$config")
        echo "$build round $r: ingest $ingest, sun $sun, weather $weather"
    done
done
remove
