#!/usr/bin/env bash
# Headless Chromium and its WebDriver (Debian packages `chromium`, `chromium-driver`) for the
# test that renders an experiment's report page (tests/test_report_page.py). Run by
# `make test` (and so by CI): does nothing when both are installed; installs them with apt
# when this user can (root on the project's machines); otherwise says what is missing.
set -euo pipefail
if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing chromium and chromium-driver (Debian packages) for the report page test"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq chromium chromium-driver >/dev/null
    exit 0
fi
echo "tools/install-browser.sh: chromium and chromedriver are missing and apt-get is not usable here;" \
     "install the Debian packages chromium and chromium-driver (tests/test_report_page.py needs them)" >&2
exit 1
