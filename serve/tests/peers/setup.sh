#!/usr/bin/env bash
# Installs the peers of the robot-interface interop tests (serve/tests/*_interop.rs): software that
# this project did not write, pinned. Idempotent and quick when everything is there; run as root on
# Debian 12 (CI, developers). Called by .ci/run before the tests.
#
#   VLA_CI_VENV   the Python venv the peers use (default: ~/.cache/vla-edge/ci-venv, as .ci/run)
set -euo pipefail
cd "$(dirname "$0")"
VENV="${VLA_CI_VENV:-$HOME/.cache/vla-edge/ci-venv}"

apt_install() {
  if [ "$#" -gt 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
  fi
}

if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi

# ---- DDS: ROS 2 node tests (serve/tests/ros2_interop.rs) ---------------------------------------
# Eclipse Cyclone DDS through PyPI's cyclonedds (bundles libddsc 11.0.1), and eProsima Fast DDS 2.9
# through Debian's libfastrtps-dev + fastddsgen (which needs a Java runtime it does not declare).
# The tests run every DDS process inside a private network namespace (unshare, ip).
dds_pkgs=()
command -v unshare >/dev/null || dds_pkgs+=(util-linux)
command -v ip >/dev/null || dds_pkgs+=(iproute2)
command -v g++ >/dev/null || dds_pkgs+=(g++)
dpkg -s libfastrtps-dev >/dev/null 2>&1 || dds_pkgs+=(libfastrtps-dev)
command -v fastddsgen >/dev/null || dds_pkgs+=(fastddsgen)
command -v java >/dev/null || dds_pkgs+=(default-jre-headless)
apt_install "${dds_pkgs[@]}"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "cyclonedds==11.0.1"
"$VENV/bin/python" -c "import cyclonedds.domain"
# The tests refuse to run DDS outside a namespace: fail here, loudly, if namespaces don't work.
if ! unshare --net --mount true 2>/dev/null && ! unshare --map-root-user --net --mount true 2>/dev/null; then
  echo "setup.sh: network namespaces are not available (unshare --net failed): the ROS 2 interop tests cannot run" >&2
  exit 1
fi
echo "setup.sh: DDS peers ready (cyclonedds==11.0.1 in $VENV, Fast DDS $(dpkg-query -W -f='${Version}' libfastrtps-dev))"
# ---- end DDS -------------------------------------------------------------------------------------
