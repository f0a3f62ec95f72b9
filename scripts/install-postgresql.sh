#!/bin/sh
# PostgreSQL server binaries from Debian's packages, for tests/test_tune_postgres.py (armcal tune on
# a PostgreSQL storage; the test starts its own server in a temporary directory). Does nothing when
# initdb is already there; needs root for apt-get. The package's own "main" cluster is not used.
set -eu
if command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-postgresql: apt-get not found; install the PostgreSQL server by hand (the tune test needs initdb and pg_ctl)" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
# apt-get update only when the package lists are missing or too old to install from
if apt-cache show postgresql >/dev/null 2>&1 && $SUDO apt-get install -y -qq postgresql >/dev/null 2>&1; then
    exit 0
fi
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq postgresql >/dev/null
