#!/usr/bin/env bash
# The REINFORCE settings probed on val (docs/results.md, "How the defaults were chosen"): each variant reruns only
# the online stage on a copy of a finished default run (its expert and offline stages, so every variant
# fine-tunes the same μ_hindsight), then scores head_rl and its random control on the val split.
#   benchmarks/reinforce_val_probes.sh RUN OUT     # RUN: a finished `python -m memctrl.train` directory
# Prints one line per variant: its overrides, head_rl's val success and keep rate (%). (Another seed is not a
# variant here: the seed is every stage's setting; docs/results.md's three-seed section covers it.)
set -euo pipefail
run=${1:?usage: reinforce_val_probes.sh RUN OUT}
out=${2:?usage: reinforce_val_probes.sh RUN OUT}
[ -f "$run/results.json" ] || { echo "$run holds no finished run (no results.json)" >&2; exit 2; }
py=${PYTHON:-python}
loo="online.baseline=loo online.group_size=4 env.num_envs=20"
variants=(
  ""
  "online.gamma=0.99"
  "online.baseline=value"
  "$loo"
  "$loo online.lr=3e-4 online.iterations=60"
  "$loo reward.success_weight=5"
  "$loo reward.success_weight=5 online.lr=3e-4 online.iterations=60"
  "$loo online.episodes_per_batch=32 online.iterations=120"
  "$loo online.episodes_per_batch=32 online.iterations=120 online.lr=3e-4"
)
mkdir -p "$out"
for i in "${!variants[@]}"; do
  overrides=${variants[$i]}
  dir="$out/v$i"
  if [ ! -f "$dir/evaluate_val/results.json" ]; then
    rm -rf "$dir" && cp -r "$run" "$dir" && rm -rf "$dir/evaluate" "$dir/evaluate_val" "$dir/run.lock"
    # shellcheck disable=SC2086  # the overrides are words
    $py -m memctrl.train output_dir="$dir" restart_stage=online stage=online $overrides > "$dir.log" 2>&1
    # shellcheck disable=SC2086
    $py -m memctrl.evaluate output_dir="$dir" $overrides eval.split=val 'eval.methods=[head_rl,random_rl]' \
      >> "$dir.log" 2>&1
  fi
  $py - "$dir/evaluate_val/results.json" "${overrides:-(the default)}" <<'EOF'
import json, sys
head = json.load(open(sys.argv[1]))["methods"]["head_rl"]
print(f"{sys.argv[2]} | head_rl {100 * head['success']['avg']:.1f} | kept {100 * head['kept_fraction']:.1f}%")
EOF
done
