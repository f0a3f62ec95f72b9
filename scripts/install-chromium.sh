#!/bin/sh
# Headless Chromium and poppler-utils (pdfinfo, pdftotext, pdftoppm) from Debian's packages, for
# tests/test_report.py: the HTML report is opened in a real browser and its PDF (Chromium's
# --print-to-pdf) is read back with poppler. Does nothing when both are already there; needs root
# (or sudo) for apt-get.
set -eu
need=""
if ! command -v chromium >/dev/null 2>&1 && [ ! -x /usr/bin/chromium ]; then
    need="$need chromium"
fi
if ! command -v pdftotext >/dev/null 2>&1 || ! command -v pdfinfo >/dev/null 2>&1; then
    need="$need poppler-utils"
fi
if [ -z "$need" ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-chromium: apt-get not found; install$need by hand (the report test needs /usr/bin/chromium, pdfinfo and pdftotext)" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
# shellcheck disable=SC2086  # $need is a list of package names
$SUDO apt-get install -y -qq $need >/dev/null
