#!/bin/bash
# Our `atari-ppo` beside CleanRL's `ppo_atari.py` on Breakout, 300k steps, seeds 1-5, on one
# machine: each seed's two runs at the same time (one torch thread each, 2 runs at a time),
# so that both runs of a seed see the same CPU, packages and load.
#
#   CLEANRL=<a checkout of vwxyzjn/cleanrl with cleanrl/ppo_atari_gym1.py> \
#     bash docs/results/cleanrl_atari/run_comparison.sh      # from the repository root
#
# `ppo_atari_gym1.py` is CleanRL's `cleanrl/ppo_atari.py` with the changes Gymnasium 1.x needs,
# listed in README.md here (CleanRL's code is not committed). It needs `pip install tyro`.
# Our runs import a pinned worktree of COMMIT (python -P: no current directory ahead of
# PYTHONPATH; checked below). OUT (default sweeps/cleanrl_atari) holds the worktree, the run
# directories and the logs (not committed). A seed already committed is skipped. Then the
# finished runs go into runs/ here and table.py prints the table.
set -euo pipefail
cd "$(dirname "$0")/../../.."
ROOT=$PWD
OUT=${OUT:-sweeps/cleanrl_atari}
COMMIT=${COMMIT:-8ed3a6c}
STEPS=300000
HERE=docs/results/cleanrl_atari
: "${CLEANRL:?set CLEANRL to a checkout of vwxyzjn/cleanrl holding cleanrl/ppo_atari_gym1.py}"
CLEANRL=$(cd "$CLEANRL" && pwd)
mkdir -p "$OUT"
[ -d "$OUT/wt_$COMMIT" ] || git worktree add -f "$OUT/wt_$COMMIT" "$COMMIT"
where=$(PYTHONPATH="$OUT/wt_$COMMIT" python -P -c "import pome_cli; print(pome_cli.__file__)")
case "$where" in "$ROOT/$OUT/wt_$COMMIT/"*) ;; *) echo "wt_$COMMIT imports $where" >&2; exit 1;; esac
cleanrl_commit=$(git -C "$CLEANRL" rev-parse HEAD)

ours() {  # ours SEED
  local dir="$OUT/runs/atari-ppo/Breakout/seed$1"
  [ -f "$HERE/runs/atari-ppo/Breakout/seed$1/episodes.csv" ] && return
  [ -f "$dir/checkpoints/final.pt" ] && return
  if [ -f "$dir/checkpoints/latest.pt" ]; then
    PYTHONPATH="$OUT/wt_$COMMIT" python -P -m pome_cli run --resume "$dir"
  else
    PYTHONPATH="$OUT/wt_$COMMIT" python -P -m pome_cli run --preset atari-ppo --env Breakout \
      --total-timesteps "$STEPS" --seed "$1" --run-dir "$dir" torch_threads=1
  fi
}
cleanrl() {  # cleanrl SEED: its stdout is the log that episodes.py reads
  local dir="$OUT/runs/cleanrl-ppo_atari/Breakout/seed$1"
  [ -f "$HERE/runs/cleanrl-ppo_atari/Breakout/seed$1/episodes.csv" ] && return
  mkdir -p "$dir"
  [ -f "$dir/done" ] && return
  (cd "$dir" && OMP_NUM_THREADS=1 PYTHONPATH="$CLEANRL" python "$CLEANRL/cleanrl/ppo_atari_gym1.py" \
     --seed "$1" --total-timesteps "$STEPS" --no-cuda > stdout.log 2>&1)
  echo "OMP_NUM_THREADS=1 python cleanrl/ppo_atari_gym1.py --seed $1 --total-timesteps $STEPS --no-cuda" > "$dir/command.txt"
  python "$HERE/episodes.py" episodes "$dir/stdout.log" --into "$dir"
  touch "$dir/done"
}
for seed in ${SEEDS:-1 2 3 4 5}; do
  started=$(date -u +%Y-%m-%dT%H:%M:%S+00:00)
  ours "$seed" > "$OUT/ours-$seed.log" 2>&1 &
  cleanrl "$seed" > "$OUT/cleanrl-$seed.log" 2>&1 &
  wait
  # the finished pair into the committed folder, each with the provenance of its code
  src="$OUT/runs/atari-ppo/Breakout/seed$seed"
  if [ -f "$src/checkpoints/final.pt" ]; then
    dest="$HERE/runs/atari-ppo/Breakout/seed$seed"; mkdir -p "$dest"
    cp "$src/config.yaml" "$src/metrics.csv" "$src/episodes.csv" "$dest/"
    python "$HERE/episodes.py" provenance --into "$dest" --implementation pome \
      --commit "$(git rev-parse "$COMMIT")" --started-at "$started"
  fi
  src="$OUT/runs/cleanrl-ppo_atari/Breakout/seed$seed"
  if [ -f "$src/done" ]; then
    dest="$HERE/runs/cleanrl-ppo_atari/Breakout/seed$seed"; mkdir -p "$dest"
    cp "$src/episodes.csv" "$src/command.txt" "$dest/"
    python "$HERE/episodes.py" provenance --into "$dest" --implementation cleanrl \
      --commit "$cleanrl_commit" --started-at "$started"
  fi
done
python "$HERE/table.py"
