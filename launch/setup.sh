#!/usr/bin/env bash
# Sets up a fresh machine: the system library open3d needs, Chromium for the browser
# tools' tests, a virtual environment in .venv, and the pinned requirements. Safe to run
# again: every step is skipped when done.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d links against libusb-1.0 even in its CPU build.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "[setup] installing libusb-1.0 (needed by open3d)"
    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1) || \
      (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)
  else
    echo "[setup] warning: libusb-1.0 is missing and apt-get is unavailable; open3d may fail to import" >&2
  fi
fi

# The browser tools' tests drive Debian's Chromium headless (shapegen_jax/browser/headless.py).
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "[setup] installing chromium and chromium-driver (browser tests, screenshots)"
    (apt-get install -y -qq chromium chromium-driver >/dev/null 2>&1) || \
      (apt-get update -qq >/dev/null && apt-get install -y -qq chromium chromium-driver >/dev/null)
  else
    echo "[setup] warning: chromium/chromedriver missing and apt-get is unavailable; the browser tests will fail" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  python3 -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(sha256sum requirements.txt | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing requirements"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r requirements.txt
  .venv/bin/python -m pip install -q -e . --no-deps
  echo "$want" > "$stamp"
fi
