#!/usr/bin/env bash
# Make sure Debian's PostgreSQL 15 server binaries are at /usr/lib/postgresql/15/bin: the ledger tests start a
# throwaway server on 127.0.0.1 with them (tests/pg_server.py). Idempotent. The package's own cluster service is
# not needed, and is not started while it installs.
set -euo pipefail
. "$(dirname "$0")/apt_ensure.sh"
INITDB=/usr/lib/postgresql/15/bin/initdb
apt_ensure "the ledger tests" "test -x $INITDB" postgresql-15
"$INITDB" --version >&2
