#!/usr/bin/env bash
# Prepares what `cargo build --features ramdepth-cli/cuda` and the cuda
# device need, from PyPI alone (no GitHub), and prints what to export:
#
#   eval "$(tools/cuda-offline.sh)"     # prepare (or verify), then export
#   CARGO_TARGET_DIR=... cargo build --workspace --features ramdepth-cli/cuda --bin ramdepth
#
# Progress and errors go to stderr; stdout carries only `export` lines.
# A second run downloads nothing: it verifies the install and prints the
# same exports. Exit status 1, with a message naming what is missing, when
# something cannot be prepared.
#
# Why: burn 0.22.1's `cuda` feature pulls cubecl-cuda 0.11.3, which compiles
# kernels through cubecl-llvm and llvm-sys 231 (LLVM 23.1, NVPTX target).
# Their build script, tracel-llvm-bundler 23.1.0-4, downloads a prebuilt
# LLVM from GitHub unless `$XDG_DATA_HOME/tracel/tracel-llvm-23.1.0-4`
# (`~/.local/share/...` without XDG_DATA_HOME; the `dirs` crate's
# data_local_dir) exists and holds a `.tracel-llvm-installed` marker
# (tracel-llvm-bundler's src/config.rs and build.rs). It then links
# against whatever `bin/llvm-config` in that folder reports. PyPI's
# `mlc-llvm-static` (LLVM 23.1.1 static libraries, headers, llvm-config)
# and `mlc-llvm-static-extra-targets` (adds NVPTX) provide such a folder;
# this script links it there and writes the marker.
#
# At run time the LLVM backend (cubecl-cuda's default: its `cpp` feature,
# NVRTC, is off in burn's build) links CUDA's libdevice into kernels that
# call math functions: cubecl-llvm 0.11.3's src/nvptx/libdevice.rs reads
# `$CUDA_PATH/nvvm/libdevice/libdevice.10.bc`, or without CUDA_PATH the
# first of /usr/local/cuda, /opt/cuda, /usr/lib/cuda, /usr holding
# `nvvm/libdevice`. PyPI's `nvidia-cuda-nvcc-cu12` ships that file under
# `site-packages/nvidia/cuda_nvcc`, which is what CUDA_PATH is set to here
# when the machine has no toolkit of its own (a toolkit under
# /usr/local/cuda etc. is left to cubecl's own lookup). cubecl-cuda's
# `install::cuda_path()` reads CUDA_PATH too, but only for NVRTC's include
# path (the `cpp` backend), unused here. The driver itself (libcuda.so.1)
# cannot come from PyPI: it comes with the NVIDIA driver.
#
# Export the same CUDA_PATH for the build and for the runs: cudarc's build
# script is rerun when CUDA_PATH changes (`rerun-if-env-changed`), which
# rebuilds cudarc and every crate above it.
#
# Environment:
#   RAMDEPTH_CUDA_CACHE  where the venv and the downloaded wheels live
#                        (default ~/.cache/ramdepth-cuda). Its wheels/
#                        folder can be filled on a machine that reaches
#                        PyPI and carried to one that reaches nothing: pip
#                        then installs from it without the network.
#   PYTHON               the Python that makes the venv (default python3).
set -euo pipefail

llvm_version=23.1.1.post0
nvcc_package=nvidia-cuda-nvcc-cu12
nvcc_version=12.9.86
bundle_name=tracel-llvm-23.1.0-4
llvm_major_minor=23.1

cache=${RAMDEPTH_CUDA_CACHE:-$HOME/.cache/ramdepth-cuda}
venv=$cache/venv
wheels=$cache/wheels
python=${PYTHON:-python3}
data_home=${XDG_DATA_HOME:-$HOME/.local/share}
bundle=$data_home/tracel/$bundle_name

say() { echo "cuda-offline: $*" >&2; }
fail() {
  echo "cuda-offline: error: $*" >&2
  exit 1
}

# The installed version of a package in the venv, empty if none.
installed_version() {
  "$venv/bin/python" - "$1" <<'PY' 2>/dev/null || true
import importlib.metadata as m, sys
try:
    print(m.version(sys.argv[1]))
except m.PackageNotFoundError:
    pass
PY
}

# Whether the package index answers for a package: empty if it does, else
# why not (pip itself reports an unreachable index as "no version found").
index_unreachable() {
  local index=${PIP_INDEX_URL:-}
  [[ -n "$index" ]] || index=$("$venv/bin/python" -m pip config list 2>/dev/null | sed -n "s/^[^=]*index-url='\(.*\)'$/\1/p" | head -1)
  "$venv/bin/python" - "${index:-https://pypi.org/simple}" "$1" <<'PY' 2>&1 || true
import os, ssl, sys, urllib.request
index, package = sys.argv[1].rstrip("/"), sys.argv[2]
cafile = os.environ.get("PIP_CERT")
context = ssl.create_default_context(cafile=cafile) if cafile else ssl.create_default_context()
try:
    urllib.request.urlopen(f"{index}/{package}/", timeout=30, context=context).close()
except Exception as e:
    print(f"{index}: {e}")
PY
}

# pip's failure explained: the index unreachable, a version it does not
# have, or something else.
explain_pip_failure() {
  local package=$1 version=$2 log=$3 unreachable
  unreachable=$(index_unreachable "$package")
  if [[ -n "$unreachable" ]]; then
    fail "pip cannot reach the package index to download $package==$version, and $wheels does not hold it: $unreachable"
  elif grep -qiE 'No matching distribution|Could not find a version' "$log"; then
    fail "the package index has no wheel of $package==$version for this platform and Python ($("$venv/bin/python" -V 2>&1)); wrong version? pip said: $(grep -m1 -iE 'Could not find a version|No matching' "$log" | cut -c1-300)"
  else
    fail "pip failed on $package==$version: $(tail -3 "$log" | tr '\n' ' ' | cut -c1-300) (full log: $log)"
  fi
}

# Installs package==version into the venv unless it is there already:
# downloads the wheel into $wheels (unless it is there), then installs from
# $wheels alone.
ensure_package() {
  local package=$1 version=$2 have log
  have=$(installed_version "$package")
  if [[ "$have" == "$version" ]]; then
    say "$package $version: installed"
    return
  fi
  [[ -z "$have" ]] || say "$package: $have installed, $version wanted; replacing it"
  mkdir -p "$wheels"
  log=$cache/pip-$package.log
  if ! "$venv/bin/python" -m pip install --no-index --find-links "$wheels" --quiet "$package==$version" >"$log" 2>&1; then
    say "$package $version: downloading from PyPI into $wheels"
    "$venv/bin/python" -m pip download --only-binary=:all: --dest "$wheels" "$package==$version" >"$log" 2>&1 || explain_pip_failure "$package" "$version" "$log"
    "$venv/bin/python" -m pip install --no-index --find-links "$wheels" --quiet "$package==$version" >>"$log" 2>&1 || explain_pip_failure "$package" "$version" "$log"
  fi
  have=$(installed_version "$package")
  [[ "$have" == "$version" ]] || fail "$package: pip installed '${have:-nothing}', not $version (log: $log)"
  say "$package $version: installed from $wheels"
}

# 1. The venv.
mkdir -p "$cache"
if [[ ! -x "$venv/bin/python" ]]; then
  command -v "$python" >/dev/null || fail "no $python to make the venv with (set PYTHON)"
  say "making the venv $venv"
  "$python" -m venv "$venv" >&2 || fail "'$python -m venv' failed (Debian: apt-get install python3-venv)"
fi
"$venv/bin/python" -m pip --version >/dev/null 2>&1 || fail "the venv $venv has no pip (remove it and run again)"

# 2. LLVM with NVPTX, and libdevice.
ensure_package mlc-llvm-static "$llvm_version"
ensure_package mlc-llvm-static-extra-targets "$llvm_version"
ensure_package "$nvcc_package" "$nvcc_version"

prefix=$("$venv/bin/python" -m mlc_llvm_static.config --prefix 2>/dev/null) || fail "'python -m mlc_llvm_static.config --prefix' failed in $venv (mlc-llvm-static broken? remove $venv and run again)"
llvm_config=$prefix/bin/llvm-config
[[ -x "$llvm_config" ]] || fail "no executable llvm-config in the mlc-llvm-static prefix $prefix"

# 3. The version llvm-sys 231 wants, with NVPTX.
check_llvm() {
  local config=$1 version targets
  version=$("$config" --version) || fail "$config --version failed"
  [[ "$version" == "$llvm_major_minor".* ]] || fail "wrong LLVM version at $config: $version; llvm-sys 231 (cubecl-llvm 0.11.3) needs LLVM $llvm_major_minor"
  targets=$("$config" --targets-built) || fail "$config --targets-built failed"
  [[ " $targets " == *" NVPTX "* ]] || fail "LLVM at $config was built without NVPTX (targets: $targets); for the PyPI LLVM, mlc-llvm-static-extra-targets==$llvm_version adds it"
  say "LLVM $version at $(dirname "$(dirname "$config")"), targets: $targets"
}
check_llvm "$llvm_config"

# The system libraries LLVM's static archives link against (llvm-config
# --system-libs: zlib and zstd here), as the final link will ask for them:
# the development packages' libX.so, not just the runtime's libX.so.N.
system_libs=$("$llvm_config" --link-static --system-libs)
cc=${CC:-cc}
command -v "$cc" >/dev/null || fail "no C compiler ($cc): tracel-llvm-bundler compiles LLVM's target wrappers with one (Debian: apt-get install gcc)"
missing=()
for flag in $system_libs; do
  echo 'int main(void) { return 0; }' | "$cc" -x c - -o /dev/null "$flag" 2>/dev/null || missing+=("$flag")
done
if ((${#missing[@]})); then
  packages=$(for flag in "${missing[@]}"; do
    case $flag in -lz) echo zlib1g-dev ;; -lzstd) echo libzstd-dev ;; -lxml2) echo libxml2-dev ;; -ltinfo | -lncurses) echo libncurses-dev ;; *) echo "(the package with lib${flag#-l}.so)" ;; esac
  done | paste -sd' ' -)
  fail "the linker cannot find ${missing[*]}, which LLVM's static libraries need (llvm-config --system-libs: $system_libs); Debian: apt-get install $packages"
fi
say "system libraries for LLVM: $system_libs, all linkable"

# 4. The bundler's folder and its marker.
mkdir -p "$(dirname "$bundle")"
if [[ -L "$bundle" ]]; then
  if [[ "$(readlink "$bundle")" != "$prefix" ]]; then
    say "re-pointing $bundle from $(readlink "$bundle") to $prefix"
    ln -sfn "$prefix" "$bundle"
  fi
elif [[ -d "$bundle" ]]; then
  # A real folder: tracel's own download (marked) or a broken one.
  [[ -f "$bundle/.tracel-llvm-installed" ]] || fail "$bundle is a folder without the .tracel-llvm-installed marker (an interrupted download?); remove it and run again"
  say "$bundle is tracel's own LLVM bundle, not this script's; leaving it"
  [[ -x "$bundle/bin/llvm-config" ]] && check_llvm "$bundle/bin/llvm-config"
elif [[ -e "$bundle" ]]; then
  fail "$bundle exists and is neither a folder nor a link; remove it and run again"
else
  ln -sfn "$prefix" "$bundle"
  say "linked $bundle -> $prefix"
fi
if [[ -L "$bundle" && ! -f "$prefix/.tracel-llvm-installed" ]]; then
  touch "$prefix/.tracel-llvm-installed"
  say "wrote the marker $prefix/.tracel-llvm-installed"
fi
[[ -f "$bundle/.tracel-llvm-installed" ]] || fail "no marker at $bundle/.tracel-llvm-installed after linking"

# 5. libdevice, and what to export.
purelib=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
cuda_path=$purelib/nvidia/cuda_nvcc
libdevice=$cuda_path/nvvm/libdevice/libdevice.10.bc
[[ -f "$libdevice" ]] || fail "$nvcc_package $nvcc_version is installed but $libdevice is missing"
say "libdevice: $libdevice"

if [[ -n "${CUDA_PATH:-}" && -f "$CUDA_PATH/nvvm/libdevice/libdevice.10.bc" ]]; then
  say "CUDA_PATH=$CUDA_PATH already holds libdevice; keeping it"
  cuda_path=$CUDA_PATH
else
  for root in /usr/local/cuda /opt/cuda /usr/lib/cuda /usr; do
    if [[ -d "$root/nvvm/libdevice" ]]; then
      say "note: $root has a CUDA toolkit's libdevice; CUDA_PATH below points cubecl at the PyPI copy instead"
      break
    fi
  done
fi
if ! grep -q 'libcuda\.so\.1' <<<"$(ldconfig -p 2>/dev/null)"; then
  say "note: no CUDA driver (libcuda.so.1) on this machine: the build works, \`--device cuda\` will be refused"
fi
say "ready; export this for the build and the runs:"
echo "export CUDA_PATH=$cuda_path"
