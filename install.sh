#!/usr/bin/env bash
# Install graspdb into ./.venv (system libraries first, where missing) and run the main job.
#   bash install.sh            install, then run `graspdb demo`
#   bash install.sh --no-demo  install only (CI)
#   bash install.sh --cuda     also JAX's CUDA 12 build (an NVIDIA GPU and its driver; combines with --no-demo)
# The Ray executor's package (graspdb[ray]) is always installed.
set -euo pipefail
cd "$(dirname "$0")"

demo=1
cuda=0
for arg in "$@"; do
  case "$arg" in
    --no-demo) demo=0 ;;
    --cuda) cuda=1 ;;
    *) echo "install.sh: unknown option $arg (expected --no-demo, --cuda)" >&2; exit 2 ;;
  esac
done

# open3d's wheel links libGL, libEGL and libusb-1.0 (Debian: libgl1 libegl1 libusb-1.0-0).
missing=()
for pair in libGL.so.1:libgl1 libEGL.so.1:libegl1 libusb-1.0.so.0:libusb-1.0-0; do
  lib=${pair%%:*}; pkg=${pair##*:}
  ldconfig -p 2>/dev/null | grep -q "$lib" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "install.sh: installing system libraries: ${missing[*]}"
  if [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: need root for apt-get (missing: ${missing[*]})" >&2; exit 1
  fi
  DEBIAN_FRONTEND=noninteractive apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

py=${PYTHON:-python3}
"$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "install.sh: Python >= 3.11 required" >&2; exit 1; }
[ -x .venv/bin/python ] || "$py" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test,ray]'
if [ $cuda -eq 1 ]; then
  # the CUDA plugin of exactly the jax installed, so jaxlib and the plugin agree
  jaxv=$(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("jax"))')
  .venv/bin/python -m pip install -q "jax[cuda12]==$jaxv"
  .venv/bin/python -c 'import jax; d = jax.devices(); print("install.sh: JAX devices:", ", ".join(f"{x.platform}:{x.device_kind}" for x in d)); import sys; sys.exit(d[0].platform != "gpu")' \
    || echo "install.sh: warning: JAX's CUDA build is installed but sees no GPU (driver, CUDA_VISIBLE_DEVICES?); JAX runs on the CPU" >&2
fi
echo "install.sh: installed graspdb into $(pwd)/.venv"

if [ $demo -eq 1 ]; then
  .venv/bin/graspdb demo
fi
