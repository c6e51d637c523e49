#!/bin/sh
# Open3D's wheels link against libusb-1.0, which a new Debian machine lacks
# ("libusb-1.0.so.0: cannot open shared object file"). Install it as root, or
# say exactly what to run and stop.
set -e
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
CMD="apt-get install -y libusb-1.0-0"
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing the system library Open3D needs: $CMD"
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || {
        apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
    ldconfig -p | grep -q 'libusb-1.0.so.0' || { echo "error: $CMD did not provide libusb-1.0.so.0" >&2; exit 1; }
    exit 0
fi
echo "error: Open3D needs the system library libusb-1.0-0. Run as root: $CMD" >&2
exit 1
