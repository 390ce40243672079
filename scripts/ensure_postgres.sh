#!/usr/bin/env bash
# Make sure Debian's PostgreSQL 15 server binaries are at /usr/lib/postgresql/15/bin: the ledger tests start a
# throwaway server on 127.0.0.1 with them (tests/pg_server.py). Idempotent: does nothing when initdb is already
# there. As root it installs the package (the package's own cluster service is not needed by the tests); otherwise
# it prints the command and fails.
set -euo pipefail
INITDB=/usr/lib/postgresql/15/bin/initdb

if [ -x "$INITDB" ]; then
  exit 0
fi

install="apt-get update && apt-get install -y --no-install-recommends postgresql-15"
if [ "$(id -u)" != "0" ]; then
  echo "$INITDB is missing (the ledger tests need it). As root, run:" >&2
  echo "  $install" >&2
  exit 1
fi

echo "$INITDB is missing: installing Debian's postgresql-15 package" >&2
export DEBIAN_FRONTEND=noninteractive
# The package would create and start its own cluster on port 5432; the tests start their own server instead, so
# nothing is started while it installs (policy-rc.d exit 101 = "action forbidden"), unless a policy already exists.
policy=/usr/sbin/policy-rc.d
if [ ! -e "$policy" ]; then
  printf '#!/bin/sh\nexit 101\n' > "$policy"
  chmod +x "$policy"
  trap 'rm -f "$policy"' EXIT
fi
# A fresh image has empty package lists; update only when apt does not know the package yet.
if ! apt-cache show postgresql-15 >/dev/null 2>&1; then
  apt-get update -qq
fi
if ! apt-get install -y -qq --no-install-recommends postgresql-15 >/dev/null; then
  apt-get update -qq  # stale lists give 404s for superseded package versions
  apt-get install -y -qq --no-install-recommends postgresql-15 >/dev/null
fi
if [ ! -x "$INITDB" ]; then
  echo "apt-get installed postgresql-15 but $INITDB is still missing" >&2
  exit 1
fi
"$INITDB" --version >&2
