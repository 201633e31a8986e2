#!/usr/bin/env bash
# Installs the peer of the iceoryx2 interop test (serve/tests/ipc_interop.rs): the official iceoryx2
# Python package of exactly the crate's release, plus numpy. Idempotent; a few seconds when the venv
# is there. Prints the line to export VLA_IPC_PYTHON.
#
#   VLA_CI_VENV   the Python venv (default: ~/.cache/vla-edge/ci-venv, as .ci/run)
set -euo pipefail
cd "$(dirname "$0")"
VENV="${VLA_CI_VENV:-$HOME/.cache/vla-edge/ci-venv}"
# One pin for both sides: iceoryx2 releases refuse each other's shared memory.
IOX2_VERSION=0.10.0
NUMPY_VERSION=2.4.6

lock_version=$(awk '/^name = "iceoryx2"$/ {getline; gsub(/[^0-9.]/, ""); print; exit}' ../../../../Cargo.lock)
if [ "$lock_version" != "$IOX2_VERSION" ]; then
  echo "ipc/setup.sh: Cargo.lock has iceoryx2 $lock_version but the Python peer is pinned to $IOX2_VERSION: move both together" >&2
  exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "iceoryx2==$IOX2_VERSION" "numpy==$NUMPY_VERSION"
"$VENV/bin/python" vla_ipc_peer.py version --expect "$IOX2_VERSION" >/dev/null
# The test runs in a private mount namespace with its own tmpfs /dev/shm: fail here if it can't.
if ! unshare --mount --propagation private true 2>/dev/null && ! unshare --map-root-user --mount true 2>/dev/null; then
  echo "ipc/setup.sh: mount namespaces are not available (unshare --mount failed); set VLA_IPC_SHARED_SHM=1 to run the iceoryx2 tests with prefix isolation only" >&2
  exit 1
fi
echo "ipc/setup.sh: iceoryx2==$IOX2_VERSION and numpy==$NUMPY_VERSION in $VENV; export VLA_IPC_PYTHON=$VENV/bin/python"
