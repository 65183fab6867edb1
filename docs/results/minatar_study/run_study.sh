#!/bin/bash
# The MinAtar study of what in POME matters (issue: evidence a researcher can trust): one
# `pome sweep` per variant, the five MinAtar games x 5 seeds x 500k steps, 1 CPU per run and
# 2 runs at a time. Rerunning the script resumes every sweep where it stopped. After each
# sweep, its finished runs' CSVs and config.yaml go to docs/results/minatar_study/runs/
# (committed; never checkpoints), from which the report is made:
#
#   pome report docs/results/minatar_study/runs --out docs/results/minatar_study/report
#
# OUT (default sweeps/minatar_study) holds the sweeps themselves (not committed).
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=${OUT:-sweeps/minatar_study}
GAMES=MinAtar/Asterix-v1,MinAtar/Breakout-v1,MinAtar/Freeway-v1,MinAtar/Seaquest-v1,MinAtar/SpaceInvaders-v1
HERE=docs/results/minatar_study
VARIANTS=(minatar-ppo minatar-pome "$HERE/variants/pome-reward-driven.yaml"
          "$HERE/variants/pome-noclip.yaml" "$HERE/variants/pome-alpha0.3.yaml"
          "$HERE/variants/pome-alpha1.0.yaml")
for variant in "${VARIANTS[@]}"; do
  name=$(basename "$variant" .yaml)
  # A variant whose 25 runs are all committed is done (its sweep directory may be gone: a
  # new machine has only what is committed).
  done_runs=$(find "$HERE/runs/$name" -name episodes.csv 2>/dev/null | wc -l)
  if [ "$done_runs" -ge 25 ]; then echo "$name: all 25 runs committed"; continue; fi
  pome sweep --presets "$variant" --envs "$GAMES" --seeds 1,2,3,4,5 --out "$OUT/$name" \
    --cpus-per-run 1 --max-concurrent 2
  python docs/results/collect_finished_runs.py "$OUT/$name" --into "$HERE/runs" --keep-committed
done
