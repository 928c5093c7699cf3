#!/usr/bin/env bash
# Times builds of the loop against each other: `rally bench --loop-duration 10s` from each
# build's binary folder in turn, ROUNDS rounds, the same policy for all (a build's own default
# may differ), then the medians of the runs and of each round's ratio to the first build.
# Usage: benches/alternate_rally_bench.sh ROUNDS BIN_DIR_BASE BIN_DIR... (folders holding rally,
# sim-process and policy-process). Stop other work first: the figures are the machine's.
set -euo pipefail
rounds=$1; shift
policy="$(cd "$(dirname "$0")/.." && pwd)/trainer/tests/golden/policy.safetensors"
log=$(mktemp)
for round in $(seq 1 "$rounds"); do
  for index in $(seq 0 $(($# - 1))); do
    dirs=("$@"); dir=${dirs[$index]}
    out=$(timeout 120 "$dir/rally" bench --loop-duration 10s --policy "$policy" 2>&1)
    e2e=$(awk '/^loop_end_to_end /{print $3, $5}' <<<"$out")
    inference=$(awk '/^loop_inference /{print $3}' <<<"$out")
    floor=$(awk '/^floor_round_trip /{print $3}' <<<"$out")
    echo "$round $index $e2e $inference $floor" | tee -a "$log"
  done
done
python3 - "$log" "$@" <<'PY'
import statistics, sys
rows = [line.split() for line in open(sys.argv[1]) if len(line.split()) == 6]
builds = sys.argv[2:]
def runs(build, column):
    return {int(r[0]): float(r[column]) for r in rows if int(r[1]) == build}
for name, column in (("end to end p50", 2), ("end to end p99", 3), ("inference p50", 4), ("floor p50", 5)):
    base = runs(0, column)
    parts = [f"{builds[0]} {statistics.median(base.values()):.2f} us"]
    for build in range(1, len(builds)):
        other = runs(build, column)
        ratios = [other[r] / base[r] for r in other if r in base]
        parts.append(f"{builds[build]} {statistics.median(other.values()):.2f} us "
                     f"(ratio median {statistics.median(ratios):.3f}, {min(ratios):.2f}-{max(ratios):.2f})")
    print(f"{name}: " + " | ".join(parts))
PY
rm -f "$log"
