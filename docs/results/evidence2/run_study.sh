#!/bin/bash
# Evidence II: the paper's headline variant (α annealed 0.1 → 0) on MinAtar and MuJoCo, the
# MuJoCo presets rerun on ppo2's value-loss weight, and the clean-critic ablation. One
# `pome sweep` per (variant, env group), 1 CPU per run, 2 runs at a time, every run from one
# pinned commit (STUDY_COMMIT, checked out in a worktree under OUT). Rerunning the script
# resumes every sweep where it stopped; a group whose runs are all committed is skipped (a new
# machine has only what is committed). After each sweep its finished runs' CSVs and
# config.yaml go to docs/results/evidence2/runs/ (never checkpoints), from which the report is
# made with the code of main:
#
#   pome report docs/results/evidence2/runs/mujoco --envs Hopper-v4,Walker2d-v4 \
#       --out docs/results/evidence2/report/mujoco-falls --metric losses/entropy \
#       --compare mujoco-decay:mujoco-pome --compare mujoco-pome-clean-critic:mujoco-pome
#   pome report docs/results/evidence2/runs/mujoco --presets mujoco-ppo,mujoco-decay,mujoco-pome \
#       --out docs/results/evidence2/report/mujoco-three-tasks --metric losses/entropy \
#       --compare mujoco-decay:mujoco-pome
#   pome report docs/results/evidence2/runs/minatar docs/results/minatar_study/runs \
#       --out docs/results/evidence2/report/minatar --metric losses/entropy
#   pome report docs/results/evidence2/runs/minatar docs/results/evidence2/runs/minatar-control \
#       --out docs/results/evidence2/report/minatar-control --metric losses/entropy \
#       --compare minatar-decay:minatar-pome
#
# OUT (default sweeps/evidence2) holds the worktree and the sweeps (not committed).
set -euo pipefail
cd "$(dirname "$0")/../../.."
STUDY_COMMIT=3e9e483
OUT=${OUT:-sweeps/evidence2}
HERE=docs/results/evidence2
WT="$OUT/wt_$STUDY_COMMIT"
mkdir -p "$OUT"
[ -d "$WT" ] || git worktree add -f "$WT" "$STUDY_COMMIT"
# at that commit the presets are pome_cli.presets only in an installed wheel
[ -e "$WT/pome_cli/presets" ] || ln -s ../presets "$WT/pome_cli/presets"
export PYTHONPATH="$PWD/$WT"
# No current directory ahead of PYTHONPATH (python -P) in this script's Python processes and
# in the runs the sweep starts: every one imports the worktree's pome_cli, not the checkout's.
export PYTHONSAFEPATH=1
where=$(python -c "import pome_cli, presets; print(pome_cli.__file__, presets.__file__)")
case "$where" in "$PWD/$WT/pome_cli/"*" $PWD/$WT/"*) ;; *) echo "the study imports $where" >&2; exit 1;; esac

MINATAR=MinAtar/Asterix-v1,MinAtar/Breakout-v1,MinAtar/Freeway-v1,MinAtar/Seaquest-v1,MinAtar/SpaceInvaders-v1
FALLS=Hopper-v4,Walker2d-v4
CLEAN="$PWD/$HERE/variants/mujoco-pome-clean-critic.yaml"
# domain  sweep-name           variant         envs   runs
STUDY_GROUPS=(
  "minatar minatar-decay        minatar-decay   $MINATAR        25"
  "mujoco  mujoco-ppo-falls     mujoco-ppo      $FALLS          10"
  "mujoco  mujoco-decay-falls   mujoco-decay    $FALLS          10"
  "mujoco  mujoco-pome-falls    mujoco-pome     $FALLS          10"
  "mujoco  mujoco-clean-critic  $CLEAN          $FALLS          10"
  # HalfCheetah's mujoco-ppo and mujoco-pome runs are committed (from the sweep
  # mujoco-halfcheetah, at the same commit); its mujoco-decay runs have a sweep of their own
  "mujoco  mujoco-halfcheetah-decay mujoco-decay HalfCheetah-v4  5"
  # the same-machine control of the MinAtar comparison: PPO and constant-α POME rerun here
  "minatar-control minatar-control minatar-ppo,minatar-pome $MINATAR 50"
)
for group in "${STUDY_GROUPS[@]}"; do
  read -r domain name variant envs runs <<< "$group"
  into="$HERE/runs/$domain"
  committed=0
  for v in ${variant//,/ }; do
    preset=$(basename "$v" .yaml)
    for env in ${envs//,/ }; do
      dir=${env//\//-}                           # MinAtar/Asterix-v1 -> MinAtar-Asterix
      [[ $dir == MinAtar-* ]] && dir=${dir%-v*}
      [ -d "$into/$preset/$dir" ] || continue
      committed=$((committed + $(find "$into/$preset/$dir" -name episodes.csv | wc -l)))
    done
  done
  if [ "$committed" -ge "$runs" ]; then echo "$name: all $runs runs committed"; continue; fi
  python -m pome_cli sweep --presets "$variant" --envs "$envs" --seeds 1,2,3,4,5 \
    --out "$OUT/$name" --cpus-per-run 1 --max-concurrent 2
  # the study's commit writes no model_fit key in config.yaml; a later commit does
  if grep -rlq --include=config.yaml "^model_fit:" "$OUT/$name"; then
    echo "$name: a run's config.yaml has model_fit: not the study's commit" >&2; exit 1
  fi
  python "$HERE/../collect_finished_runs.py" "$OUT/$name" --into "$into" --keep-committed
done
