#!/usr/bin/env bash
# Debian's headless chromium for the tests that open a report in a real browser: installed
# when missing (CI on a fresh machine).  Prints its path; exit 3 where it cannot be had.
set -u
find_it() { command -v chromium || command -v chromium-browser; }
if ! find_it >/dev/null; then
  echo "chromium not found: installing Debian's chromium" >&2
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo -n"; fi
  export DEBIAN_FRONTEND=noninteractive
  ($SUDO apt-get install -y -qq chromium || ($SUDO apt-get update -qq && $SUDO apt-get install -y -qq chromium)) \
    >/dev/null 2>&1 || true
fi
find_it || { echo "chromium: NOT available (apt-get install chromium)" >&2; exit 3; }
