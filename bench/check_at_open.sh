#!/usr/bin/env bash
# The check at open, measured alone: the weather stage on a fresh copy of the foundation
# benchmark's catalogue (no seal: `quick_check` before writing) and on a copy that a command
# with nothing to do has already found whole (sealed: not checked again), alternated.
#
#   cargo build --release && python3 bench/foundation.py && python3 bench/weather.py --rounds 1
#   bench/check_at_open.sh [DRIVEMETA] [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
drivemeta=${1:-target/release/drivemeta} rounds=${2:-3}
out=${OUT:-bench/out}
source=$out/catalogue-1000000.sqlite config=$out/weather-bench.toml
catalogue=$out/check-at-open.sqlite
[ -f "$source" ] && [ -f "$config" ] || { echo "run bench/foundation.py and bench/weather.py first" >&2; exit 1; }
for r in $(seq "$rounds"); do
    for mode in fresh sealed; do
        rm -f "$catalogue" "$catalogue-wal" "$catalogue-shm" "$catalogue.checked" "$catalogue.lock"
        cp "$source" "$catalogue"
        if [ "$mode" = sealed ]; then
            "$drivemeta" --catalogue "$catalogue" --quiet run --stages sun >/dev/null
        fi
        sync
        start=$(date +%s.%N)
        "$drivemeta" --catalogue "$catalogue" --progress none --quiet run --stages weather --config "$config" >/dev/null
        end=$(date +%s.%N)
        echo "round $r $mode: $(echo "$end - $start" | bc) s"
    done
done
