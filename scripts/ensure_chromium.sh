#!/usr/bin/env bash
# Make sure Debian's headless-capable Chromium is at /usr/bin/chromium: tests/test_report.py loads the HTML
# evidence bundle in it, checks the console for errors and screenshots the page. Idempotent.
set -euo pipefail
. "$(dirname "$0")/apt_ensure.sh"
apt_ensure "the report test" "test -x /usr/bin/chromium" chromium
/usr/bin/chromium --version >&2
