#!/usr/bin/env bash
# The GPU benchmark in one call (docs/device_bench.md): forecaster train samples/s and
# 10 x 128 inference latency, MiniLM texts/s, 16 student annotations; a table beside the
# GPU targets and bench/results/device-<gpu>.json. No network needed.
#
#   bench/device/run.sh [--cpu-smoke] [--out FILE] [--budget SECONDS] [--no-install]
#                       [--only STAGE,...]   # forecaster, text_encoder, student
#   bench/device/run.sh --prepare      # here, before: fill bench/device/wheels/ (carried)
#
# --cpu-smoke: the same stages on CPU at tiny sizes (well under a minute); the JSON goes
#   to --out, else $COTDRIVE_DEVICE_OUT, else $TMPDIR/device-cpu-smoke.json.
# Each stage runs in its own process under `timeout`, inside one budget (default 480 s,
# $COTDRIVE_DEVICE_BUDGET); each writes its part of the JSON as it goes, so a stage cut
# off leaves what it measured. Exit 0: every stage ran; 1: one failed or ran out of time;
# 3: no GPU visible (one line says so); 4: the carried wheels did not install.
# --only: those stages, merged into FILE when it exists (a rerun of one stage).
set -u
cd "$(dirname "$0")/../.." || exit 1
py=${PYTHON:-python3}
smoke=0 prepare=0 install=1 only=
out=${COTDRIVE_DEVICE_OUT:-}
budget=${COTDRIVE_DEVICE_BUDGET:-480}  # whole seconds
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu-smoke) smoke=1 ;;
    --prepare) prepare=1 ;;
    --no-install) install=0 ;;
    --out) out=$2; shift ;;
    --budget) budget=$2; shift ;;
    --only) only=,$2,; shift ;;
    *) echo "run.sh: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  shift
done
wheels=bench/device/wheels
driver=bench/device/device_bench.py
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
export PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
export PIP_ROOT_USER_ACTION=ignore PIP_DISABLE_PIP_VERSION_CHECK=1

if [ "$prepare" = 1 ]; then
  # Pure-Python wheels the GPU image lacks (its own jax, flax, optax, numpy, transformers
  # and tokenizers are used), plus config + tokenizer folders of the two models (no
  # weights). EXTRA_WHEELS="name==version ..." adds more (needs an index that has them).
  mkdir -p "$wheels"
  mlc=$("$py" -c 'from importlib.metadata import version; print(version("ml_collections"))') \
    || exit 1
  # shellcheck disable=SC2086  # EXTRA_WHEELS is a list of requirement words
  "$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d "$wheels" "ml-collections==$mlc" ${EXTRA_WHEELS:-} \
    || exit 1
  "$py" "$driver" prepare --models "$wheels/models" || exit 1
  du -sh "$wheels"
  exit 0
fi

gpu=cpu-smoke
if [ "$smoke" = 0 ]; then
  smi=${NVIDIA_SMI:-nvidia-smi}
  gpu=$("$smi" --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1)
  if [ -z "$gpu" ]; then
    echo "run.sh: no NVIDIA GPU visible ($smi lists none); --cpu-smoke runs the CPU check" >&2
    exit 3
  fi
  slug=$(printf '%s' "$gpu" | tr '[:upper:]' '[:lower:]' | tr -cs 'a-z0-9' '-' | sed 's/^-//; s/-$//')
  out=${out:-bench/results/device-$slug.json}
else
  out=${out:-${TMPDIR:-/tmp}/device-cpu-smoke.json}
  # CPU, and XLA:CPU's cheapest code generation: the smoke run checks code, not speed
  export JAX_PLATFORMS=cpu
  export XLA_FLAGS="${XLA_FLAGS:-} --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
fi

export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [ "$install" = 1 ] && compgen -G "$wheels/*.whl" >/dev/null; then
  site=${TMPDIR:-/tmp}/cotdrive-device-site
  rm -rf "$site"
  if ! "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target "$site" "$wheels"/*.whl; then
    echo "run.sh: the wheels in $wheels did not install" >&2
    exit 4
  fi
  export PYTHONPATH="$PYTHONPATH:$site"
fi

mode=()
[ "$smoke" = 1 ] && mode=(--cpu-smoke)
if [ -z "$only" ] || [ ! -f "$out" ]; then
  "$py" "$driver" init --out "$out" --gpu "$gpu" --budget "$budget" "${mode[@]}" || exit 1
fi
status=()
for stage in forecaster text_encoder student; do
  [ -n "$only" ] && [ "${only#*,"$stage",}" = "$only" ] && continue
  case $stage in  # each stage's ceiling (s): 450 together, inside the 480 s budget
    forecaster) cap=210 ;;
    text_encoder) cap=90 ;;
    student) cap=150 ;;
  esac
  left=$((budget - SECONDS - 10))  # since the script began; 10 s kept for the report
  [ "$cap" -gt "$left" ] && cap=$left
  if [ "$cap" -lt 15 ]; then
    echo "=== $stage skipped: the time budget is spent"
    status+=("$stage=skipped")
    continue
  fi
  echo "=== $stage (at most $cap s)"
  t0=$SECONDS
  timeout -k 5 "$cap" "$py" "$driver" "$stage" --out "$out" "${mode[@]}"
  rc=$?
  echo "=== $stage exit $rc after $((SECONDS - t0)) s"
  [ "$rc" = 3 ] && exit 3  # no GPU: the stage said so in one line
  status+=("$stage=$rc")
done
"$py" "$driver" report --out "$out" --status "${status[@]}"
