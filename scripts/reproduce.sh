#!/usr/bin/env bash
# Runs every thesis preset (SPEC section 7) at its defaults into results/<preset>/, and every
# experiment of scripts/ablations/ (variants of a preset that test an explanation of its
# results) into results/<name>/; then drops the raw per-trial curves.csv of each (regenerate it
# by running the experiment again): what stays is the aggregated mean_curves.csv, summary.json,
# README.md, config.toml and the plots.
# Usage: scripts/reproduce.sh [name ...]   (default: all presets and ablations)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p stepstone -p stepstone-evaluator
presets=("$@")
if [ ${#presets[@]} -eq 0 ]; then
  presets=(fig4.2 fig4.3 fig4.4 fig4.5 fig5.3 fig5.4 fig5.5 fig5.6 fig5.7 fig5.8 fig5.9 fig5.10)
  for file in scripts/ablations/*.toml; do presets+=("$(basename "$file" .toml)"); done
fi
start=$(date +%s)
for p in "${presets[@]}"; do
  rm -rf "results/$p"
  # The rover presets with the exact kernel, so any machine gives these bits; the stateless
  # ones (fig4.*) have no rollouts, so no kernel.
  kernel=(--kernel portable)
  [[ "$p" == fig4.* ]] && kernel=()
  experiment="$p"
  [ -f "scripts/ablations/$p.toml" ] && experiment="scripts/ablations/$p.toml"
  ./target/release/stepstone run "$experiment" --out "results/$p" "${kernel[@]}"
  rm -f "results/$p/curves.csv"
done
echo "reproduction of ${presets[*]}: $(( $(date +%s) - start )) s wall"
python3 scripts/results_table.py
