#!/bin/sh
# Headless Chromium from Debian's packages, for tests/test_report.py (the HTML report is opened
# in a real browser). Does nothing when /usr/bin/chromium is already there; needs root for apt-get.
set -eu
if command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-chromium: apt-get not found; install Chromium by hand (the report test needs /usr/bin/chromium)" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq chromium >/dev/null
