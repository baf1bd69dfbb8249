#!/usr/bin/env bash
# The GPU check: on a machine with an NVIDIA GPU, builds with `cuda` and
# runs the parity tests on the GPU, `ramdepth bench` for wgpu and cuda at
# the paper config (inference at 384×512 and 576×768, a training step at
# 256×320; f32, bf16 and f16 where the device has them; peak GPU memory by
# polling nvidia-smi), and training of the paper config on synthetic
# BlendedMVS-layout scenes at 576×768 on 1, 2, ... GPUs. It prints one
# table at the end and is sized to fit in 10 minutes on one H100.
#
# Without a GPU (or with `--cpu`) it runs the same checks end to end on the
# CPU at small sizes: wgpu through Mesa's software Vulkan driver and flex,
# the tiny model, and data-parallel training on two replicas of the CPU.
#
#   tools/gpu-check.sh          # GPU if nvidia-smi lists one, else CPU
#   tools/gpu-check.sh --cpu    # the CPU run
#
# Environment: STEPS (training steps per device count; 200 on a GPU),
# TRAIN_MINUTES (a cap on each training run, so the whole fits in 10 min).
set -uo pipefail
cd "$(dirname "$0")/.."

gpus=0
if [[ "${1:-}" != "--cpu" ]] && command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
  gpus=$(nvidia-smi -L | grep -c '^GPU')
fi
export CUBECL_AUTOTUNE_LEVEL=${CUBECL_AUTOTUNE_LEVEL:-minimal}
work=$(mktemp -d)
rows="$work/rows.md"
: >"$rows"
row() { echo "| $* |" >>"$rows"; }

if ((gpus > 0)); then
  features="ramdepth-cli/cuda,ramdepth-tests/cuda"
  bench_devices=(wgpu cuda)
  model=paper sources=4 iterations=40 repeats=2
  inference="384x512,576x768" train_size=256x320
  run_model=paper run_h=576 run_w=768 run_iterations=40 run_sources=4
  steps=${STEPS:-200} minutes=${TRAIN_MINUTES:-1.5}
  runs=$(for n in $(seq 1 "$gpus"); do echo "cuda:$n"; done)
else
  features=""
  bench_devices=(wgpu flex)
  model=tiny sources=2 iterations=4 repeats=1
  inference="64x80" train_size=64x80
  run_model=tiny run_h=64 run_w=80 run_iterations=4 run_sources=2
  steps=${STEPS:-20} minutes=${TRAIN_MINUTES:-2}
  runs="flex:1 flex:2 wgpu:1"
fi

echo "== build (features: ${features:-default})"
build=(cargo build --workspace ${features:+--features "$features"})
if ! "${build[@]}" 2>&1 | tee "$work/build.log" | tail -3; then :; fi
if [[ -n "$features" ]] && ! grep -q '^    Finished' "$work/build.log"; then
  # burn's CUDA runtime downloads a bundled LLVM from GitHub on its first
  # build; without network access it fails. Go on with wgpu alone.
  row "build with cuda | cuda | | FAILED: $(grep -m1 -E '^error' "$work/build.log" | cut -c1-100); the checks below ran without cuda"
  features="" bench_devices=(wgpu)
  runs=$(for n in $(seq 1 "$gpus"); do echo "wgpu:$n"; done)
  cargo build --workspace || { echo "build failed"; exit 1; }
fi
bin=target/debug/ramdepth

# Peak GPU memory of the command "$@" (MiB above what was in use before),
# "-" without nvidia-smi.
peak_gpu_mib=-
with_gpu_memory() {
  if ((gpus == 0)); then
    peak_gpu_mib=-
    "$@"
    return
  fi
  local base log
  base=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | sort -n | tail -1)
  log="$work/mem.log"
  : >"$log"
  (while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits >>"$log" 2>/dev/null; sleep 0.2; done) &
  local poller=$!
  "$@"
  local rc=$?
  kill "$poller" 2>/dev/null
  wait "$poller" 2>/dev/null
  peak_gpu_mib=$(($(sort -n "$log" | tail -1) - base))
  return $rc
}

echo "== parity tests"
test_cmd=(cargo test --workspace ${features:+--features "$features"} --test parity)
if "${test_cmd[@]}" >"$work/parity.log" 2>&1; then
  row "parity tests | $(grep -o '[0-9]* passed' "$work/parity.log" | head -1) | all | pass"
else
  row "parity tests | | all | FAILED (see $work/parity.log)"
fi

echo "== bench"
for dev in "${bench_devices[@]}"; do
  for precision in f32 bf16 f16; do
    out="$work/bench-$dev-$precision.log"
    with_gpu_memory "$bin" bench --device "$dev" --precision "$precision" --model "$model" --sources "$sources" \
      --iterations "$iterations" --repeats "$repeats" --inference "$inference" --train "$train_size" >"$out" 2>&1
    if (($? != 0)); then
      row "bench $model | $dev | $precision | not run: $(grep -v XDG_RUNTIME_DIR "$out" | grep -m1 -iE 'error|cannot|unsupported' | cut -c1-100)"
      continue
    fi
    # Rows "| name | time | achieved | peak RSS |" of the bench table.
    grep -E '^\| (inference|training)' "$out" | while IFS='|' read -r _ name time achieved rss _; do
      row "bench $model:$(echo "$name" | xargs) | $dev | $precision | $(echo "$time" | xargs), $(echo "$achieved" | xargs), host peak $(echo "$rss" | xargs), GPU peak ${peak_gpu_mib} MiB"
    done
  done
done

echo "== training"
data="$work/blendedmvs"
for run in $runs; do
  device=${run%%:*} n=${run##*:}
  name="check-$device-$n"
  cat >"$work/$name.toml" <<EOF
name = "$name"
device = "$device"
output_dir = "$work/runs"
seed = 0
[model]
preset = "$run_model"
[data]
kind = "blendedmvs"
root = "$data"
height = $run_h
width = $run_w
sources = $run_sources
iterations = $run_iterations
val_iterations = $run_iterations
val_samples = 2
val_split = "holdout"
holdout_every = 4
workers = 4
[data.generate]
scenes = 8
views = 6
height = $run_h
width = $run_w
seed = 1
scene = "room"
[optim]
lr = 1e-4
weight_decay = 1e-5
beta1 = 0.9
beta2 = 0.999
eps = 1e-8
clip_norm = 1.0
gamma = 0.8
[train]
steps = $steps
batch_size = 1
devices = $n
val_every = 1000000
checkpoint_every = 1000000
log_every = 1
max_minutes = $minutes
EOF
  out="$work/train-$device-$n.log"
  with_gpu_memory "$bin" train --config "$work/$name.toml" --quiet >"$out" 2>&1
  rc=$?
  metrics="$work/runs/$name/metrics.jsonl"
  if ((rc == 0)) && [[ -f "$metrics" ]]; then
    # Steps, seconds and the last loss from the metrics log.
    summary=$(python3 - "$metrics" "$n" <<'PY'
import json, sys
steps = [json.loads(l) for l in open(sys.argv[1]) if '"loss"' in l]
last = steps[-1]
n = int(sys.argv[2])
rate = last["step"] / last["seconds"] if last["seconds"] else float("nan")
print(f'{last["step"]} steps in {last["seconds"]:.0f} s ({rate * n:.2f} samples/s), loss {steps[0]["loss"]:.3f} -> {last["loss"]:.3f}')
PY
)
    row "train $run_model ${run_h}x${run_w}, batch 1 per device | $n × $device | f32 | $summary, GPU peak ${peak_gpu_mib} MiB"
  else
    row "train $run_model ${run_h}x${run_w} | $n × $device | f32 | FAILED: $(grep -v XDG_RUNTIME_DIR "$out" | tail -1 | cut -c1-100)"
  fi
done

echo
echo "GPU check on $(if ((gpus > 0)); then nvidia-smi --query-gpu=name --format=csv,noheader | head -1; else echo "the CPU (no GPU)"; fi), $(date -u +%F), commit $(git rev-parse --short HEAD)"
echo
echo "| check | device | precision | figures |"
echo "|---|---|---|---|"
cat "$rows"
echo
echo "(logs in $work)"
