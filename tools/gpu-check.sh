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
# TRAIN_MINUTES (a cap on each training run, so the whole fits in 10 min),
# RAMDEPTH_BIN (a `ramdepth` binary built elsewhere: no build here and no
# parity tests, which need cargo), CARGO_TARGET_DIR (as cargo reads it).
#
# The cuda build runs `tools/cuda-offline.sh` first: LLVM with NVPTX and
# CUDA's libdevice from PyPI, so that it needs no GitHub; the script's
# `export CUDA_PATH=...` is applied to the build and the runs alike. The
# wgpu rows say which adapter wgpu runs on (from `vulkaninfo --summary`):
# where only a CPU software driver (Mesa's llvmpipe) is there, the table
# says so, and on a GPU machine the wgpu checks are left out rather than
# run on the CPU.
#
# Expected time of each part on a 16-core H100 machine, within a 15-minute
# loan. ESTIMATES, not measurements (no GPU had been lent when this was
# written): scaled from the 2-core figures in BENCHMARKS.md ("Build and
# tests", "GPU check").
#   machine start                        1–2 min, on the loan's clock
#   tools/cuda-offline.sh                2 s when its venv is there; about
#                                        20 s with PyPI reachable (127 MB of
#                                        wheels, 2-core figure)
#   cold build with cuda                 about 7–9 min. On 2 cores the CPU
#                                        build takes 28 min and the cuda
#                                        build 1,764 s on top of it, ~57 min
#                                        of 2-core wall time; 16 cores do
#                                        not divide that by 8: burn's
#                                        crates, cubecl's and the final link
#                                        are one long chain
#   parity tests on the GPU              1–2 min: their binary builds on top
#                                        of the build (~1 min), then each
#                                        kernel is compiled and tuned once
#                                        (wgpu on Mesa's CPU driver instead
#                                        of a GPU: 200–420 s more)
#   bench, wgpu and cuda, 3 precisions   3–4 min: six runs, each compiling
#                                        and autotuning its kernels first
#                                        (CUBECL_AUTOTUNE_LEVEL=minimal)
#   training on 1 GPU                    TRAIN_MINUTES (1.5) + ~0.5 min of
#                                        start and synthetic data
#   in all                               ~14–19 min with the build, 7–10
#                                        without: the build does not fit
#                                        in one loan with the checks.
# So on a loaned machine (it reaches no network and may have no cargo):
# build here, `strip` the binary and carry it compressed (a stripped CPU
# build is ~100 MB, ~27 MB gzipped; the cuda build 179 MB, 53 MiB with
# `gzip -6`; the carry limit is 64 MiB), then
# `RAMDEPTH_BIN=... tools/gpu-check.sh` there. Its CUDA toolkit's libdevice
# (/usr/local/cuda) serves the cuda runs; without one, carry
# tools/cuda-offline.sh's nvidia/cuda_nvcc/nvvm folder and set CUDA_PATH.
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

# The adapter wgpu runs on: wgpu_adapter names it, wgpu_gpu is 1 for a
# GPU, 0 for a CPU software driver only (Mesa's llvmpipe) or no Vulkan at
# all, empty where it cannot be told. wgpu's `wgpu` device is its default
# adapter, a GPU first; vulkaninfo lists the same Vulkan devices.
wgpu_adapter="" wgpu_gpu=""
# (grep reads a captured list: `grep -q` in a pipeline can end it early and,
# with pipefail, fail it.)
if ! grep -q 'libvulkan\.so\.1' <<<"$(ldconfig -p 2>/dev/null)"; then
  wgpu_adapter="none: no Vulkan loader (libvulkan.so.1)" wgpu_gpu=0
elif command -v vulkaninfo >/dev/null; then
  # "TYPE<tab>NAME" per device.
  vk_devices=$(vulkaninfo --summary 2>/dev/null | awk '
    /^[[:space:]]*deviceType[[:space:]]*=/ { sub(/^[^=]*=[[:space:]]*/, ""); type = $0 }
    /^[[:space:]]*deviceName[[:space:]]*=/ { sub(/^[^=]*=[[:space:]]*/, ""); print type "\t" $0 }')
  vk_gpu=$(grep -E 'DISCRETE_GPU|INTEGRATED_GPU|VIRTUAL_GPU' <<<"$vk_devices" | sort | head -1 | cut -f2)
  if [[ -n "$vk_gpu" ]]; then
    wgpu_adapter="$vk_gpu (GPU)" wgpu_gpu=1
  elif [[ -n "$vk_devices" ]]; then
    wgpu_adapter="$(cut -f2 <<<"$vk_devices" | paste -sd, -) (CPU software Vulkan, not a GPU)" wgpu_gpu=0
  else
    wgpu_adapter="none: vulkaninfo lists no Vulkan device" wgpu_gpu=0
  fi
else
  icds=$(ls /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/nvidia/share/vulkan/icd.d 2>/dev/null | grep json | paste -sd, -)
  wgpu_adapter="unknown (no vulkaninfo; Vulkan drivers: ${icds:-none found})"
fi
echo "== wgpu adapter: $wgpu_adapter"
if ((gpus > 0)) && [[ "$wgpu_gpu" == 0 ]]; then
  row "wgpu adapter | wgpu | | NOT A GPU: $wgpu_adapter; the wgpu checks were left out (they would measure the CPU)"
  bench_devices=(cuda)
elif [[ "$wgpu_gpu" == 0 && "$wgpu_adapter" == none* ]]; then
  row "wgpu adapter | wgpu | | $wgpu_adapter; the wgpu checks were left out"
  bench_devices=(flex) runs="flex:1 flex:2"
elif ((gpus == 0)) && [[ "$wgpu_gpu" == 0 ]]; then
  row "wgpu adapter | wgpu | | $wgpu_adapter, as expected without a GPU: the wgpu figures are the CPU's"
else
  row "wgpu adapter | wgpu | | $wgpu_adapter"
fi
wgpu_label=wgpu
[[ "$wgpu_gpu" == 0 ]] && wgpu_label="wgpu (not a GPU)"

# Without cuda: what is left on the GPU machine.
drop_cuda() {
  features="" bench_devices=()
  if [[ "$wgpu_gpu" != 0 ]]; then
    bench_devices=(wgpu)
    runs=$(for n in $(seq 1 "$gpus"); do echo "wgpu:$n"; done)
  else
    runs=""
  fi
}

if [[ -n "${RAMDEPTH_BIN:-}" ]]; then
  bin=$RAMDEPTH_BIN
  [[ -x "$bin" ]] || { echo "RAMDEPTH_BIN=$bin is not an executable"; exit 1; }
  echo "== no build: $bin"
  if [[ "$features" == *cuda* ]] && grep -q 'has no cuda backend' <<<"$("$bin" bench --device cuda:999999 --inference none --train none 2>&1)"; then
    row "binary | cuda | | $bin has no cuda backend; the checks below ran without cuda"
    drop_cuda
  fi
else
  if [[ "$features" == *cuda* ]]; then
    # LLVM and libdevice from PyPI (tracel-llvm-bundler would download LLVM
    # from GitHub), and CUDA_PATH for the build and the runs alike.
    echo "== tools/cuda-offline.sh"
    if cuda_env=$(tools/cuda-offline.sh 2>"$work/cuda-offline.log"); then
      eval "$cuda_env"
      row "cuda-offline.sh | cuda | | ready: LLVM with NVPTX, libdevice at ${CUDA_PATH:-?}"
    else
      row "cuda-offline.sh | cuda | | FAILED: $(grep -m1 'error:' "$work/cuda-offline.log" | cut -c1-160); the checks below ran without cuda"
      drop_cuda
    fi
  fi
  echo "== build (features: ${features:-default})"
  build=(cargo build --workspace ${features:+--features "$features"})
  build_start=$SECONDS
  if ! "${build[@]}" 2>&1 | tee "$work/build.log" | tail -3; then :; fi
  if [[ -n "$features" ]] && ! grep -q '^    Finished' "$work/build.log"; then
    # Go on without cuda.
    row "build with cuda | cuda | | FAILED: $(grep -m1 -E '^error' "$work/build.log" | cut -c1-100); the checks below ran without cuda"
    drop_cuda
    cargo build --workspace || { echo "build failed"; exit 1; }
  fi
  row "build (${features:-default features}) | | | $((SECONDS - build_start)) s"
  bin=${CARGO_TARGET_DIR:-target}/debug/ramdepth
fi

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
if [[ -n "${RAMDEPTH_BIN:-}" ]]; then
  row "parity tests | | all | not run: a prebuilt binary (RAMDEPTH_BIN), they need cargo"
elif "${test_cmd[@]}" >"$work/parity.log" 2>&1; then
  row "parity tests | $(grep -o '[0-9]* passed' "$work/parity.log" | head -1) | all | pass"
else
  row "parity tests | | all | FAILED (see $work/parity.log)"
fi

echo "== bench"
for dev in "${bench_devices[@]}"; do
  label=$dev
  [[ "$dev" == wgpu* ]] && label=$wgpu_label
  for precision in f32 bf16 f16; do
    out="$work/bench-$dev-$precision.log"
    with_gpu_memory "$bin" bench --device "$dev" --precision "$precision" --model "$model" --sources "$sources" \
      --iterations "$iterations" --repeats "$repeats" --inference "$inference" --train "$train_size" >"$out" 2>&1
    if (($? != 0)); then
      row "bench $model | $label | $precision | not run: $(grep -v XDG_RUNTIME_DIR "$out" | grep -m1 -iE 'error|cannot|unsupported' | cut -c1-180)"
      continue
    fi
    # Rows "| name | time | achieved | peak RSS |" of the bench table.
    grep -E '^\| (inference|training)' "$out" | while IFS='|' read -r _ name time achieved rss _; do
      row "bench $model:$(echo "$name" | xargs) | $label | $precision | $(echo "$time" | xargs), $(echo "$achieved" | xargs), host peak $(echo "$rss" | xargs), GPU peak ${peak_gpu_mib} MiB"
    done
  done
done

echo "== training"
data="$work/blendedmvs"
for run in $runs; do
  device=${run%%:*} n=${run##*:}
  name="check-$device-$n"
  label=$device
  [[ "$device" == wgpu ]] && label=$wgpu_label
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
    # Steps, seconds and the first and last finite losses from the metrics
    # log. A skipped step (non-finite loss or gradient) logs `"loss": null`
    # and counts as skipped; its NaN gradient norm is null too.
    summary=$(python3 - "$metrics" "$n" <<'PY'
import json, sys
records = []
for line in open(sys.argv[1]):
    try:
        records.append(json.loads(line))
    except ValueError:
        pass  # a line cut short by a stop
steps = [r for r in records if "loss" in r and isinstance(r.get("step"), int)]
if not steps:
    print("no training step in the metrics log")
    sys.exit()
finite = [r["loss"] for r in steps if isinstance(r["loss"], (int, float))]
skipped = sum(1 for r in steps if r["loss"] is None or r.get("skipped"))
last = steps[-1]
seconds = last.get("seconds") if isinstance(last.get("seconds"), (int, float)) else 0.0
n = int(sys.argv[2])
rate = last["step"] / seconds if seconds else float("nan")
loss = f"loss {finite[0]:.3f} -> {finite[-1]:.3f}" if finite else "no finite loss"
print(f'{last["step"]} steps in {seconds:.0f} s ({rate * n:.2f} samples/s), {loss}' + (f", {skipped} skipped" if skipped else ""))
PY
) || summary="the metrics log could not be read ($metrics)"
    row "train $run_model ${run_h}x${run_w}, batch 1 per device | $n × $label | f32 | $summary, GPU peak ${peak_gpu_mib} MiB"
  else
    row "train $run_model ${run_h}x${run_w} | $n × $label | f32 | FAILED: $(grep -v XDG_RUNTIME_DIR "$out" | tail -1 | cut -c1-100)"
  fi
done

echo
echo "GPU check on $(if ((gpus > 0)); then nvidia-smi --query-gpu=name --format=csv,noheader | head -1; else echo "the CPU (no GPU)"; fi), wgpu on $wgpu_adapter, $(date -u +%F), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
echo
echo "| check | device | precision | figures |"
echo "|---|---|---|---|"
cat "$rows"
echo
echo "(logs in $work)"
