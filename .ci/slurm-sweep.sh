#!/usr/bin/env bash
# A tiny sweep through a single-node Slurm, end to end: submit the job array, wait, delete two
# result files, resubmit only the missing tasks, aggregate, and compare with the same sweep
# run locally. Usage: .ci/slurm-sweep.sh path/to/stepstone
set -euo pipefail
exe=$(realpath "$1")
cd "$(dirname "$0")/.."
S=$(.ci/slurm-up.sh)
export SLURM_CONF="$S/slurm.conf"
trap 'scontrol shutdown > /dev/null 2>&1 || true' EXIT
work=$(mktemp -d /tmp/stepstone-slurm-sweep.XXXXXX)
cat > "$work/exp.toml" <<'TOML'
name = "r"
rewards = ["G", "Dpp"]
[rover.learner]
pool_size = 4
[rover.domain]
rovers = [4]
pois = 4
coupling = 2
TOML
cat > "$work/sweep.toml" <<'TOML'
name = "slurm-ci"
experiments = ["exp.toml"]
seeds = [1, 2]
trials = 2
generations = 8
TOML

wait_job() { # job id
  for _ in $(seq 600); do
    [ -z "$(squeue -h -j "$1" 2> /dev/null)" ] && return 0
    sleep 0.2
  done
  echo "job $1 did not finish" >&2; squeue >&2; exit 1
}

"$exe" sweep "$work/sweep.toml" --out "$work/slurm" --slurm --chunk 2 --max-running 2
job=$(sbatch --parsable "$work/slurm/slurm/sweep.sbatch")
wait_job "$job"
"$exe" sweep status "$work/sweep.toml" --out "$work/slurm" | tee "$work/status1"
grep -q "8 of 8 trials done" "$work/status1"

rm "$work/slurm/trials/0000001.json" "$work/slurm/trials/0000006.json"
"$exe" sweep status "$work/sweep.toml" --out "$work/slurm" | tee "$work/status2"
tasks=$(sed -n 's/^missing array tasks (chunk 2): //p' "$work/status2")
[ "$tasks" = "0,3" ] || { echo "expected tasks 0,3 to be missing, got '$tasks'" >&2; exit 1; }
job=$(sbatch --parsable --array="$tasks" "$work/slurm/slurm/sweep.sbatch")
wait_job "$job"
"$exe" sweep status "$work/sweep.toml" --out "$work/slurm" | grep -q "8 of 8 trials done"

"$exe" sweep "$work/sweep.toml" --out "$work/local" --in-process --workers 2 2> /dev/null
"$exe" sweep aggregate "$work/sweep.toml" --out "$work/slurm" --no-plots > /dev/null
"$exe" sweep aggregate "$work/sweep.toml" --out "$work/local" --no-plots > /dev/null
for cell in r-seed1 r-seed2; do
  cmp "$work/slurm/$cell/curves.csv" "$work/local/$cell/curves.csv"
  cmp "$work/slurm/$cell/summary.json" "$work/local/$cell/summary.json"
done
rm -rf "$work"
echo "slurm sweep: submitted, resubmitted the missing tasks, aggregated; identical to the local run"
