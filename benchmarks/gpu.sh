#!/usr/bin/env bash
# B3 on a GPU: N = 100,000 independent Eq. 2 fits with JAX on CUDA, then the table.
#
#   bash benchmarks/gpu.sh            # N = 100,000 (a few minutes on one H100-class GPU)
#   bash benchmarks/gpu.sh 20000      # another N
#   FREEFLIGHT_GPU_DRY_RUN=1 bash benchmarks/gpu.sh 300    # rehearse on a CPU (no GPU needed)
#
# Environment: PYTHON (default python3), CHUNK (flights per compiled call, default
# 16384 on a GPU), JAX_CUDA ("jax[cuda12]" by default: what to pip install when the
# installed jax sees no GPU). Results: benchmarks/results/b3_gpu.json (or
# b3_gpu_dry_run.json).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
N=${1:-100000}
DRY=${FREEFLIGHT_GPU_DRY_RUN:-}

has_gpu() { "$PY" - <<'PY' 2>/dev/null
import sys, jax
sys.exit(0 if any(d.platform == "gpu" for d in jax.devices()) else 1)
PY
}

# freeflight is pure Python: where its dependencies are installed (a GPU image with
# jax, diffrax, optimistix, equinox, lineax, numpy, pandas, matplotlib, threadpoolctl),
# the source folder is enough, and no network is needed; otherwise pip installs it.
if ! "$PY" -c "import freeflight" 2>/dev/null; then
  export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
fi
if ! "$PY" -c "import freeflight" 2>/dev/null; then
  echo "installing freeflight (editable) and its dependencies"
  "$PY" -m pip install --quiet -e . || { echo "cannot import or install freeflight" >&2; exit 1; }
fi
"$PY" -c "import freeflight, jax; print('freeflight from', freeflight.__file__, '| jax', jax.__version__)"

if [ -z "$DRY" ]; then
  if ! has_gpu; then
    version=$("$PY" -c "import jax; print(jax.__version__)" 2>/dev/null || true)
    echo "jax sees no GPU: installing ${JAX_CUDA:-jax[cuda12]} (matching jax ${version:-any})"
    if [ -n "$version" ]; then
      "$PY" -m pip install --quiet "${JAX_CUDA:-jax[cuda12]}==${version}" \
        || "$PY" -m pip install --quiet "${JAX_CUDA:-jax[cuda12]}"
    else
      "$PY" -m pip install --quiet "${JAX_CUDA:-jax[cuda12]}"
    fi
  fi
  if ! has_gpu; then
    echo "no GPU visible to jax (nvidia-smi and the CUDA wheels?); for a CPU rehearsal set FREEFLIGHT_GPU_DRY_RUN=1" >&2
    exit 1
  fi
  "$PY" -c "import jax; print('devices:', jax.devices())"
  CHUNK=${CHUNK:-16384}
  NAME=b3_gpu
  export XLA_PYTHON_CLIENT_PREALLOCATE=false   # report what the batch needs, not a preallocated pool
else
  echo "dry run on the CPU (FREEFLIGHT_GPU_DRY_RUN set): N = $N"
  export JAX_PLATFORMS=cpu
  CHUNK=${CHUNK:-128}
  NAME=b3_gpu_dry_run
fi

SMALL=$(( N < 1000 ? N : 1000 ))
"$PY" benchmarks/b3_throughput.py --sizes "$SMALL" "$N" --devices 1 --chunk "$CHUNK" --name "$NAME"
