#!/usr/bin/env bash
# Installs octservo into ./.venv on a fresh Debian machine (12 "bookworm", Python 3.11).
#   scripts/install.sh          the console and its CLI
#   scripts/install.sh --test   the same plus the test tools (and Debian's chromium,
#                               postgresql: the store tests run on PostgreSQL too, and
#                               prometheus: the dashboard's queries are run through it)
# Native libraries: the Open3D wheel links libGL, libEGL, libX11, libudev, libusb-1.0, libidn2
# and libgomp; a fresh Debian lacks at least libusb-1.0-0 (then `import open3d` fails).
set -euo pipefail
cd "$(dirname "$0")/.."

extras="."
apt_packages=(libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libidn2-0 libgomp1)
if [[ "${1:-}" == "--test" ]]; then
  extras=".[test]"
  apt_packages+=(chromium)  # the console's end-to-end tests drive Debian's headless Chromium
  # The store tests start a throwaway PostgreSQL server of their own (initdb, pg_ctl).
  apt_packages+=(postgresql)
  # tests/monitoring/test_prometheus.py runs every dashboard query through Debian's Prometheus
  # (its own, on a free port: the service the package may start is not used).
  apt_packages+=(prometheus)
fi
python_bin="${PYTHON:-python3}"
if ! "$python_bin" -c 'import ensurepip, venv' >/dev/null 2>&1; then
  apt_packages+=(python3-venv)
fi
missing=()
for p in "${apt_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  if [[ $(id -u) -ne 0 ]]; then
    echo "install.sh: needs these Debian packages: ${missing[*]}" >&2
    echo "  run: sudo apt-get install -y ${missing[*]}   (then run this script again)" >&2
    exit 1
  fi
  echo "install.sh: apt-get install ${missing[*]}" >&2
  DEBIAN_FRONTEND=noninteractive apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

"$python_bin" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
  echo "install.sh: octservo needs Python >= 3.11 ($python_bin is $("$python_bin" -V))" >&2
  exit 1
}
[[ -x .venv/bin/python ]] || "$python_bin" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e "$extras"
.venv/bin/python -c 'import open3d' || { echo "install.sh: open3d does not import" >&2; exit 1; }
echo "install.sh: ready (.venv)" >&2
