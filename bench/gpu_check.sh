#!/usr/bin/env bash
# The learner's GPU checks, as one prepared script for a machine with one CUDA GPU
# (about 8 minutes on one H100; nothing is downloaded beyond `pip install -e ".[bench]"`).
#
#   bash bench/gpu_check.sh            # results under $OUT, or bench/gpu_check_out/
#   STAGES="tests cli throughput" bash bench/gpu_check.sh     # a subset, in this order
#   ROOFLINE=1 bash bench/gpu_check.sh  # throughput.py's per-phase kernel roofline too
#
# Stages (each under its own time limit, each writing its log under the results folder;
# a failing stage is reported and the next one runs):
#   setup       pip install -e ".[bench]", nvidia-smi, torch's view of the GPU;
#   tests       tests/learning/test_gpu_path.py with the slow tests (the CUDA variants run here:
#               device plumbing, no per-step host sync, pinned transfers, compile=default and
#               compile=reduce-overhead training a tiny iteration), tests/learning/test_ppo_update.py;
#   cli         `pome run --device cuda` (2 iterations of atari-ppo), `pome eval --device cuda`
#               of its checkpoint, `pome sweep --gpus-per-run 0.5` of 2 CartPole runs (their
#               logs must say `device cuda`);
#   throughput  bench/throughput.py --device cuda: atari-ppo, atari-nondecay and SB3 PPO on
#               Breakout, 2 alternated repeats; then both presets with compile=reduce-overhead
#               (the warm-up iterations hold the compilation), 1 repeat, without SB3;
#   model-fit   (not in the default STAGES: STAGES=model-fit) bench/throughput.py --device cuda:
#               atari-ppo, atari-nondecay with model_fit=inline and =background (the dynamics
#               model's fit beside the update on the GPU), 2 alternated repeats, without SB3.
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS="${OUT:-bench/gpu_check_out}"
mkdir -p "$RESULTS"
STAGES="${STAGES:-setup tests cli throughput}"
# ROOFLINE=1: bench/throughput.py also times each phase's kernels alone (off: minutes more).
ROOFLINE_FLAG=$([ "${ROOFLINE:-0}" = 1 ] && echo "" || echo "--no-roofline")
PY="${PYTHON:-python}"
STATUS="$RESULTS/status.txt"
: > "$STATUS"

stage() {  # stage NAME SECONDS COMMAND...: runs COMMAND under a time limit, logs it
  local name=$1 limit=$2
  shift 2
  local start=$SECONDS
  echo "=== $name (limit ${limit}s): $*" | tee -a "$RESULTS/$name.log"
  timeout --signal=INT --kill-after=20 "$limit" "$@" >> "$RESULTS/$name.log" 2>&1
  local code=$?
  echo "$name: exit $code, $((SECONDS - start)) s" | tee -a "$STATUS"
  tail -n 15 "$RESULTS/$name.log"
  return 0
}

for s in $STAGES; do
  case $s in
    setup)
      stage setup 240 $PY -m pip install -q -e ".[bench]"
      if ! $PY -c "import pome_cli, stable_baselines3" > /dev/null 2>&1; then
        # Offline machine: the same install, from the packages already there.
        stage setup-offline 120 $PY -m pip install -q --no-build-isolation --no-deps -e .
      fi
      nvidia-smi > "$RESULTS/nvidia-smi.txt" 2>&1
      $PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
'available', torch.cuda.is_available(), torch.cuda.get_device_name(0) \
if torch.cuda.is_available() else '')" | tee "$RESULTS/torch.txt"
      ;;
    tests)
      stage tests 180 $PY -m pytest -q -m "slow or not slow" -p no:cacheprovider \
        tests/learning/test_gpu_path.py tests/learning/test_ppo_update.py -rs
      ;;
    cli)
      rm -rf "$RESULTS/run" "$RESULTS/sweep"
      stage cli-run 120 $PY -m pome_cli run --preset atari-ppo --env Breakout --device cuda \
        --total-timesteps 2048 --run-dir "$RESULTS/run"
      stage cli-eval 60 $PY -m pome_cli eval "$RESULTS/run/checkpoints/final.pt" --device cuda \
        --episodes 2 --json "$RESULTS/eval.json"
      stage cli-sweep 150 $PY -m pome_cli sweep --presets cartpole-ppo --envs CartPole-v1 \
        --seeds 1,2 --total-timesteps 1024 --cpus-per-run 2 --gpus-per-run 0.5 \
        --out "$RESULTS/sweep"
      if grep -rl "device cuda" "$RESULTS/sweep" --include='*.log' > /dev/null 2>&1; then
        echo "cli-sweep: the runs' logs say device cuda" | tee -a "$STATUS"
      else
        echo "cli-sweep: NO run log says device cuda" | tee -a "$STATUS"
      fi
      ;;
    throughput)
      stage throughput-eager 330 $PY bench/throughput.py --device cuda --suites atari \
        --presets atari-ppo,atari-nondecay --repeats 2 --iterations 5 --warmup 1 $ROOFLINE_FLAG \
        --json "$RESULTS/throughput_cuda.json" --markdown "$RESULTS/throughput_cuda.md"
      stage throughput-compiled 300 $PY bench/throughput.py --device cuda --suites atari \
        --presets atari-ppo,atari-nondecay --repeats 1 --iterations 5 --warmup 2 --no-sb3 \
        --no-roofline \
        --override compile=reduce-overhead \
        --json "$RESULTS/throughput_cuda_compiled.json" \
        --markdown "$RESULTS/throughput_cuda_compiled.md"
      ;;
    model-fit)
      stage model-fit 330 $PY bench/throughput.py --device cuda --suites atari \
        --presets atari-ppo,atari-nondecay+model_fit=inline,atari-nondecay+model_fit=background \
        --repeats 2 --iterations 5 --warmup 1 --no-sb3 --no-roofline \
        --json "$RESULTS/throughput_cuda_model_fit.json" \
        --markdown "$RESULTS/throughput_cuda_model_fit.md"
      ;;
    *)
      echo "unknown stage $s (setup, tests, cli, throughput, model-fit)" | tee -a "$STATUS"
      ;;
  esac
done
echo "=== status"
cat "$STATUS"
for f in "$RESULTS"/throughput_cuda*.md; do
  [ -f "$f" ] && { echo "=== $f"; cat "$f"; }
done
exit 0
