#!/usr/bin/env bash
# One cheap stage alone (sun or weather), builds rotated, for changes smaller than the noise of
# a whole city run: each build ingests the 1,000,000-frame city once into a catalogue of its own
# (its schema, its page size); each round copies that catalogue, makes it as a nightly job finds
# it (found whole and sealed, so no check at open; for the weather stage, its sun rows written),
# and times the stage. Prints each run's wall, user and system seconds, then the medians and
# the median of the rounds' ratios to the first build's: on a shared machine whose speed drifts
# by half within minutes, a round's builds run minutes apart at most, and the ratios keep what
# the medians of each build's times lose.
#
#   python3 bench/foundation.py && python3 bench/weather.py --rounds 1
#   bench/stage_alone.sh weather 10 /tmp/drivemeta-old /tmp/drivemeta-new [MORE BUILDS...]
#
# OUT (default bench/out) and FRAMES (default 1000000): where those benchmarks wrote their city.
set -euo pipefail
cd "$(dirname "$0")/.."
stage=$1 rounds=$2
shift 2
builds=("$@")
case "$stage" in sun | weather) ;; *) echo "the stage: sun or weather" >&2; exit 1 ;; esac
out=$(realpath -m "${OUT:-bench/out}")
manifest=$(realpath "$out/manifest-${FRAMES:-1000000}.csv")
config=$(realpath "$out/weather-bench.toml")
work=$out/stage-alone
mkdir -p "$work"
remove() { rm -f "$1" "$1"-wal "$1"-shm "$1".lock "$1".checked; }
for i in "${!builds[@]}"; do
    remove "$work/base-$i.sqlite"
    "${builds[$i]}" --catalogue "$work/base-$i.sqlite" --progress none --quiet ingest "$manifest" >/dev/null
done
catalogue=$work/run.sqlite
results=$work/runs.txt
: >"$results"
for r in $(seq "$rounds"); do
    for k in "${!builds[@]}"; do
        i=$(((k + r - 1) % ${#builds[@]}))
        build=${builds[$i]}
        base=("$build" --catalogue "$catalogue" --progress none --quiet)
        remove "$catalogue"
        cp "$work/base-$i.sqlite" "$catalogue"
        if [ "$stage" = weather ]; then
            "${base[@]}" run --stages sun >/dev/null
        else
            # A build before `catalogue check` (169843e) checks at every open, as its nightly
            # jobs did: its time keeps the check.
            "${base[@]}" catalogue check >/dev/null 2>&1 || true
        fi
        sync
        times=$({ /usr/bin/time -f "%e %U %S" "${base[@]}" run --stages "$stage" --config "$config" >/dev/null; } 2>&1 | tail -1)
        echo "round $r build $i ($build): $stage $times (wall, user, system s)"
        echo "$r $i $times" >>"$results"
    done
done
remove "$catalogue"
python3 - "$results" "${builds[@]}" <<'EOF'
import statistics, sys
runs = [line.split() for line in open(sys.argv[1])]
builds = sys.argv[2:]
wall = {(int(r), int(i)): float(w) for r, i, w, _, _ in runs}
for i, build in enumerate(builds):
    mine = [run for run in runs if int(run[1]) == i]
    medians = [statistics.median(float(run[k]) for run in mine) for k in (2, 3, 4)]
    line = f"{build}: median wall {medians[0]:.2f} s, user {medians[1]:.2f} s, system {medians[2]:.2f} s"
    if i > 0:
        ratios = [wall[(r, i)] / wall[(r, 0)] for (r, j) in wall if j == 0 and (r, i) in wall]
        line += f"; per-round ratio to {builds[0]}: median {statistics.median(ratios):.3f}"
        line += f" ({min(ratios):.2f}-{max(ratios):.2f})"
    print(line)
EOF
