#!/usr/bin/env bash
# Build the compiled load generators (bench/loadgen: gRPC and HTTP) and the service's compiled
# gRPC front (service/grpc_api/front.cc), installing Debian's gRPC C++ development packages
# first when they are missing (CI on a fresh machine).
set -u
PY=${1:-.venv/bin/python}
PKGS=$("$PY" -c "from koopline.bench.loadgen import DEBIAN_PACKAGES; print(DEBIAN_PACKAGES)") || exit 1
have() { "$PY" -c "import sys; from koopline.bench.loadgen import missing_tools; sys.exit(missing_tools() is not None)"; }
if ! have; then
  echo "gRPC C++ tools not found: installing Debian's $PKGS" >&2
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo -n"; fi
  ($SUDO apt-get install -y -qq $PKGS || ($SUDO apt-get update -qq && $SUDO apt-get install -y -qq $PKGS)) \
    >/dev/null 2>&1 || true
fi
if ! have; then  # exit 3: unavailable here (2 and 1: the build itself failed)
  echo "loadgen: NOT available (install $PKGS); koopline loadtest falls back to the Python gRPC client" >&2
  exit 3
fi
exec "$PY" -c "from koopline.bench.loadgen import HTTP_GENERATOR, ensure_built; from koopline.model_store.settings import KooplineSettings; t = KooplineSettings().tools_dir; print('loadgen:', ensure_built(tools_dir=t)); print('loadgen:', ensure_built(HTTP_GENERATOR, t)); from koopline.service.grpc_api.native import build_front; print('grpc-front:', build_front(t))"
