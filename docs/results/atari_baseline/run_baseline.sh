#!/bin/bash
# The Breakout baseline: `atari-ppo` Breakout, 300k steps, seeds 1-5, one torch thread a run,
# two runs at a time, at two commits (each from its own worktree), then the finished runs'
# CSVs and config.yaml into docs/results/atari_baseline/runs/<commit>/ and the table:
#
#   bash docs/results/atari_baseline/run_baseline.sh        # from the repository root
#
# A seed already committed is skipped; a run whose checkpoints/latest.pt exists is resumed. OUT (default sweeps/atari_baseline)
# holds the worktrees and the run directories (not committed).
set -euo pipefail
cd "$(dirname "$0")/../../.."
ROOT=$PWD
OUT=${OUT:-sweeps/atari_baseline}
COMMITS=(79b6120 7bff0f0)
mkdir -p "$OUT"
for commit in "${COMMITS[@]}"; do
  [ -d "$OUT/wt_$commit" ] || git worktree add -f "$OUT/wt_$commit" "$commit"
  # those commits found their presets as pome_cli/presets only when installed
  [ -e "$OUT/wt_$commit/pome_cli/presets" ] || ln -s ../presets "$OUT/wt_$commit/pome_cli/presets"
done
# -P (PYTHONSAFEPATH): no current directory ahead of PYTHONPATH, so that each run imports its
# worktree's pome_cli, not the checkout's it is started from
for commit in "${COMMITS[@]}"; do
  where=$(PYTHONPATH="$OUT/wt_$commit" python -P -c "import pome_cli; print(pome_cli.__file__)")
  case "$where" in "$ROOT/$OUT/wt_$commit/"*) ;; *) echo "wt_$commit imports $where" >&2; exit 1;; esac
done
run() {  # run COMMIT SEED
  local dir="$OUT/runs/$1/atari-ppo/Breakout/seed$2"
  # committed already (a new machine has only what is committed), or finished here
  if [ -f "docs/results/atari_baseline/runs/$1/atari-ppo/Breakout/seed$2/episodes.csv" ]; then return; fi
  if [ -f "$dir/checkpoints/final.pt" ]; then return; fi
  if [ -f "$dir/checkpoints/latest.pt" ]; then
    PYTHONPATH="$OUT/wt_$1" python -P -m pome_cli run --resume "$dir"
  else
    PYTHONPATH="$OUT/wt_$1" python -P -m pome_cli run --preset atari-ppo --env Breakout \
      --total-timesteps 300000 --seed "$2" --run-dir "$dir" torch_threads=1
  fi
}
for seed in 1 2 3 4 5; do
  run "${COMMITS[0]}" "$seed" > "$OUT/${COMMITS[0]}-$seed.log" 2>&1 &
  run "${COMMITS[1]}" "$seed" > "$OUT/${COMMITS[1]}-$seed.log" 2>&1 &
  wait
done
for commit in "${COMMITS[@]}"; do
  [ -d "$OUT/runs/$commit" ] || continue
  python docs/results/collect_finished_runs.py "$OUT/runs/$commit" \
    --into docs/results/atari_baseline/runs/"$commit" --keep-committed
done
python docs/results/atari_baseline/table.py
echo "done: $ROOT/docs/results/atari_baseline/runs"
