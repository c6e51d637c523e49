#!/bin/sh
# The system packages pip cannot provide. As root they are installed with
# apt-get; otherwise the script says exactly what to run.
# - libusb-1.0-0: Open3D's wheels link against libusb-1.0, which a new Debian
#   machine lacks ("libusb-1.0.so.0: cannot open shared object file"). Nothing
#   imports without it, so its absence stops the set-up.
# - chromium: the browser tests/test_view_browser.py drives through Playwright
#   (Playwright's own browser download is never used). Only that test needs it,
#   so without root its absence is a warning and that test skips.
set -e
has_libusb() { ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }
has_chromium() { command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; }
MISSING=""
has_libusb || MISSING="libusb-1.0-0"
has_chromium || MISSING="${MISSING:+$MISSING }chromium"
[ -z "$MISSING" ] && exit 0
CMD="apt-get install -y $MISSING"
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing the system packages the project needs: $CMD"
    # shellcheck disable=SC2086  # MISSING is a list of package names
    apt-get install -y -q $MISSING >/dev/null 2>&1 || {
        apt-get update -q >/dev/null && apt-get install -y -q $MISSING >/dev/null; }
    has_libusb || { echo "error: $CMD did not provide libusb-1.0.so.0" >&2; exit 1; }
    has_chromium || { echo "error: $CMD did not provide a chromium executable" >&2; exit 1; }
    exit 0
fi
if ! has_libusb; then
    echo "error: Open3D needs the system library libusb-1.0-0. Run as root: $CMD" >&2
    exit 1
fi
echo "warning: tests/test_view_browser.py needs Chromium and will skip. Run as root: $CMD" >&2
