#!/usr/bin/env bash
# Sets up ./.venv with everything ovmap needs (idempotent; `make setup` calls it).
# Order matters: torch + torchvision first (pinned, taken from this machine's wheel cache),
# then torch-scatter built against that torch (no wheel on PyPI; ~6.5 min once, then pip's
# wheel cache), then the package itself with its dev extras.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

# open3d needs libusb at import; its offscreen renderer needs Vulkan (used in a subprocess only).
# chromium: the viewer's end-to-end test loads ovmap-view's page in it, headless (WebGL on
# SwiftShader); SKIP_BROWSER=1 leaves it out (that test is then skipped, saying why).
APT_PKGS="libusb-1.0-0 libgomp1 libvulkan1 mesa-vulkan-drivers"
[ "${SKIP_BROWSER:-0}" = 1 ] || APT_PKGS="$APT_PKGS chromium"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "setup: installing Debian packages:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi

# torch and torchvision at the pinned version, probed once: the disk check and the install read it.
has_torch=0
"$VENV/bin/python" -c "import torch, torchvision; assert torch.__version__.startswith('2.14.1')" \
  2>/dev/null && has_torch=1

# Installing torch takes about 8 GB (its CUDA build from this disk): refuse early, naming the
# place, rather than fail half-installed with pip's "No space left on device".
if [ "$has_torch" = 0 ]; then
  mkdir -p "$(dirname "$VENV")"
  free_kb=$(df -Pk "$(dirname "$VENV")" | awk 'NR==2 {print $4}')
  tmp_kb=$(df -Pk "${TMPDIR:-/tmp}" | awk 'NR==2 {print $4}')
  need_kb=$((10 * 1024 * 1024)) need_tmp_kb=$((2 * 1024 * 1024))
  if [ "$free_kb" -lt "$need_kb" ] || [ "$tmp_kb" -lt "$need_tmp_kb" ]; then
    echo "setup: not enough disk: $((free_kb / 1024)) MB free for $VENV (needs about 10 GB)," \
      "$((tmp_kb / 1024)) MB free in ${TMPDIR:-/tmp} (needs 2 GB); free some space and rerun" >&2
    exit 1
  fi
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip
[ "$has_torch" = 1 ] || $PIP install -q torch==2.14.1 torchvision==0.29.1
$VENV/bin/python -c "import torch_scatter" 2>/dev/null \
  || { echo "setup: building torch-scatter (about 6.5 min the first time)"; \
       $PIP install -q torch-scatter --no-build-isolation; }
$PIP install -q -e '.[live,view,sam,dev]'
$VENV/bin/python -c "import ovmap, eval, open3d, kornia, open_clip, torch_scatter; print('setup: ok')"
