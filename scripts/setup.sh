#!/usr/bin/env bash
# Set up ici on a fresh machine: the system library Open3D needs, a virtual environment, the package.
# Idempotent: re-running only installs what is missing. Used by `make demo` and `make test`.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "setup: ici needs Python >= 3.11; $PYTHON is $("$PYTHON" --version 2>&1)" >&2
  exit 1
fi

# Open3D's wheel links against libusb-1.0 (Debian: libusb-1.0-0); without it `import open3d` fails.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
  if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing libusb-1.0-0 (needed by Open3D)" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: Open3D needs the system library libusb-1.0; run: sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

# The tests load `ici report`'s HTML pages in a real browser: Debian's headless Chromium (skipped without it).
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
  if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing chromium (the tests open ici report's pages in it)" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
  else
    echo "setup: no Chromium; the browser test of ici report will be skipped (sudo apt-get install chromium)" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.ici-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing ici and its Python packages into $VENV (1-3 minutes the first time)" >&2
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -e '.[test]'
  touch "$stamp"
  echo "setup: done" >&2
fi
"$VENV/bin/python" -c 'import open3d, cv2, tifffile, imagecodecs, numpy, click, tqdm' \
  || { echo "setup: the installed packages do not import; see the error above" >&2; exit 1; }
