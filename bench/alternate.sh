#!/usr/bin/env bash
# Two builds side by side: the foundation, weather and PostgreSQL benchmarks, each build in
# turn, the order swapped every round (the first run of a pair tends to find a cooler, quieter
# machine). Prints each run's table row; take the medians.
#
#   cargo build --release && cp target/release/drivemeta /tmp/drivemeta-new
#   git worktree add /tmp/old OLD_COMMIT && (cd /tmp/old && cargo build --release --target-dir "$PWD/target-old")
#   bench/alternate.sh /tmp/old/target-old/release/drivemeta /tmp/drivemeta-new [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 rounds=${3:-4}
# Absolute: the weather benchmark writes the cache's path into its configuration.
out=$(realpath -m "${OUT:-bench/out}")
pair() {
    if [ $(($1 % 2)) -eq 1 ]; then echo "old new"; else echo "new old"; fi
}
bin() {
    if [ "$1" = old ]; then echo "$old"; else echo "$new"; fi
}
for r in $(seq "$rounds"); do
    for b in $(pair "$r"); do
        echo "== foundation round $r $b"
        python3 bench/foundation.py --drivemeta "$(bin "$b")" --out "$out" | tail -1
    done
done
# The weather benchmark reads the foundation benchmark's 1,000,000-frame catalogue.
for r in $(seq "$rounds"); do
    for b in $(pair "$r"); do
        echo "== weather round $r $b"
        python3 bench/weather.py --drivemeta "$(bin "$b")" --out "$out" --rounds 3 | tail -1
    done
done
for r in $(seq $(((rounds + 1) / 2))); do
    for b in $(pair "$r"); do
        echo "== postgres round $r $b"
        python3 bench/postgres.py --drivemeta "$(bin "$b")" --out "$out" --frames 200000 --workers 1,2 | grep worker
    done
done
