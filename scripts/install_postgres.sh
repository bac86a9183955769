#!/usr/bin/env bash
# PostgreSQL for the database tests: Debian's `postgresql` package when its server binaries
# are missing. The tests start a throwaway server from them (tests/pg_server.py), so nothing
# is started or enabled here. As root with apt-get only; elsewhere it says what is missing.
set -euo pipefail

have_server() {
    command -v initdb >/dev/null 2>&1 || compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null
}

if have_server; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq >/dev/null
    # The package's post-install creates the unprivileged `postgres` user the tests run the
    # server as; without systemd it starts no cluster of its own.
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >/dev/null
    have_server || { echo "postgresql was installed but initdb is not found" >&2; exit 1; }
else
    echo "note: PostgreSQL's server (initdb, pg_ctl) is missing; the PostgreSQL tests will be skipped" >&2
    echo "      (install Debian's postgresql package, or set SGSWEEP_TEST_POSTGRES_URL to a server's admin URL)" >&2
fi
