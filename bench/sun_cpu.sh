#!/usr/bin/env bash
# The sun stage's wall and CPU time (user + system) over a fresh 1,000,000-frame catalogue,
# builds alternated: each round ingests bench/foundation.py's manifest with each build in turn
# and times `run --stages sun` alone. Prints each build's times per round; take the medians.
#
#   python3 bench/foundation.py      # makes bench/out/manifest-1000000.csv
#   bench/sun_cpu.sh ROUNDS /tmp/drivemeta-old /tmp/drivemeta-new [MORE BUILDS...]
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=$1
shift
manifest=$(realpath bench/out/manifest-1000000.csv)
catalogue=$(realpath -m bench/out/sun-cpu.sqlite)
declare -A walls cpus
for r in $(seq "$rounds"); do
    for build in "$@"; do
        rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked
        "$build" --catalogue "$catalogue" --progress none --quiet ingest "$manifest" >/dev/null
        sync
        read -r wall user sys < <({ /usr/bin/time -f "%e %U %S" "$build" --catalogue "$catalogue" \
            --progress none --quiet run --stages sun >/dev/null; } 2>&1 | tail -1)
        walls[$build]+=" $wall"
        cpus[$build]+=" $(awk "BEGIN { print $user + $sys }")"
    done
done
for build in "$@"; do
    echo "$build: wall s${walls[$build]}; CPU s${cpus[$build]}"
done
rm -f "$catalogue" "$catalogue"-wal "$catalogue"-shm "$catalogue".lock "$catalogue".checked
