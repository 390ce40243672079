#!/usr/bin/env bash
# Make sure Debian's headless-capable Chromium is at /usr/bin/chromium: tests/test_report.py loads the HTML
# evidence bundle in it, checks the console for errors and screenshots the page. Idempotent: does nothing when
# chromium is already there. As root it installs the package; otherwise it prints the command and fails.
set -euo pipefail
CHROMIUM=/usr/bin/chromium

if [ -x "$CHROMIUM" ]; then
  exit 0
fi

install="apt-get update && apt-get install -y --no-install-recommends chromium"
if [ "$(id -u)" != "0" ]; then
  echo "$CHROMIUM is missing (the report test needs it). As root, run:" >&2
  echo "  $install" >&2
  exit 1
fi

echo "$CHROMIUM is missing: installing Debian's chromium package" >&2
export DEBIAN_FRONTEND=noninteractive
# A fresh image has empty package lists; update only when apt does not know the package yet.
if ! apt-cache show chromium >/dev/null 2>&1; then
  apt-get update -qq
fi
if ! apt-get install -y -qq --no-install-recommends chromium >/dev/null; then
  apt-get update -qq  # stale lists give 404s for superseded package versions
  apt-get install -y -qq --no-install-recommends chromium >/dev/null
fi
if [ ! -x "$CHROMIUM" ]; then
  echo "apt-get installed chromium but $CHROMIUM is still missing" >&2
  exit 1
fi
"$CHROMIUM" --version >&2
