#!/usr/bin/env bash
# What running plugins out of process costs: episodes per second in process (--isolate
# none) against every plugin isolated (--isolate all), for the experts (160 episodes of
# pick-n-pack) and for the shipped MuST (the main job's 40 episodes). Each run ROUNDS
# times (default 4), alternating; the fastest of each counts, since on a shared VM a run
# is only ever slowed by its neighbours. Reports are compared episode for episode.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace >/dev/null
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
time_run() { # name, then the eval arguments; prints seconds
    local start end
    start=$(date +%s.%N)
    ./target/release/must eval "$@" >/dev/null
    end=$(date +%s.%N)
    python3 -c "print($end - $start)"
}
best() { printf '%s\n' "$@" | sort -g | head -1; }
expert=(--task tasks/pick-n-pack.toml --policy expert --episodes-per-goal 40)
model=(--task tasks/pick-n-pack.toml --policy model --model models/default
       --episodes-per-goal 10 --seed 1000 --videos 0 --plots 0)
declare -A t
for what in expert model; do
    for _ in $(seq "${ROUNDS:-4}"); do for iso in none all; do
        declare -n args=$what
        rm -rf "${out:?}/$what-$iso"
        s=$(time_run "${args[@]}" --isolate "$iso" --out "$out/$what-$iso")
        t[$what-$iso]="${t[$what-$iso]:-} $s"
    done; done
    python3 - "$out/$what-none/report.json" "$out/$what-all/report.json" <<'PY'
import json, sys
a, b = (json.load(open(p))["episode_results"] for p in sys.argv[1:])
assert a == b, "isolated and in-process reports differ"
PY
done
for what in expert model; do
    n=$([ "$what" = expert ] && echo 160 || echo 40)
    a=$(best ${t[$what-none]}); b=$(best ${t[$what-all]})
    python3 -c "print(f'$what: in process {$a:.2f} s ({$n/$a:.1f} episodes/s), isolated {$b:.2f} s ({$n/$b:.1f} episodes/s), isolated/in-process throughput {$a/$b:.2f}')"
done
echo "reports identical episode for episode"
