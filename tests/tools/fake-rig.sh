#!/bin/sh
# A fake hardware rig for tests/command_rig.rs, driven by a profile's
# [rig.command] templates the way a vendor tool would be:
#
#   fake-rig.sh setup                 forget the LED and table position
#   fake-rig.sh led N                 select LED N (0-based)
#   fake-rig.sh rotate STEP DEG       turn the table to step STEP (DEG degrees)
#   fake-rig.sh capture OUT           "capture": copy the pre-made image of the
#                                     selected (LED, step) to OUT
#   fake-rig.sh teardown              lights off
#
# The images come from a capture folder the virtual rig wrote with
# `scan --keep-captures` (frame_NNNN.png, NNNN = step * LEDs + led), so a scan
# through this rig must rebuild the virtual rig's ABTF exactly. Capture reads
# the LED and step from the state the other commands left, so a scan that
# skips a select or a turn (for instance after a resume) gets the wrong image
# or an error.
#
# Environment:
#   FAKE_RIG_DIR            state, the counter of capture calls and `log`
#   FAKE_RIG_SOURCE         the capture folder with the pre-made images
#   FAKE_RIG_LEDS           LEDs per step
#   FAKE_RIG_FAIL_CAPTURE=K the K-th capture call fails (exit 3, a stderr line)
#   FAKE_RIG_FAIL_LED=1     every LED selection fails (exit 4, a stderr line)
#   FAKE_RIG_HANG_CAPTURE=K the K-th capture call hangs (its pid in hang.pid)
#   FAKE_RIG_BAD_IMAGE=1    capture writes a file that is not an image
set -eu
d=$FAKE_RIG_DIR
cmd=$1
shift
log() { echo "$*" >>"$d/log"; }

case "$cmd" in
setup)
    rm -f "$d/led" "$d/rotary"
    log "setup"
    ;;
led)
    if [ -n "${FAKE_RIG_FAIL_LED:-}" ]; then
        echo "led driver: no response on /dev/ttyUSB0 (simulated)" >&2
        exit 4
    fi
    echo "$1" >"$d/led"
    log "led $1"
    ;;
rotate)
    echo "$1" >"$d/rotary"
    log "rotate $1 $2"
    ;;
capture)
    out=$1
    n=$(($(cat "$d/captures" 2>/dev/null || echo 0) + 1))
    echo "$n" >"$d/captures"
    if [ "$n" = "${FAKE_RIG_HANG_CAPTURE:-}" ]; then
        echo "camera: waiting for trigger" >&2
        echo $$ >"$d/hang.pid"
        exec sleep 60
    fi
    if [ "$n" = "${FAKE_RIG_FAIL_CAPTURE:-}" ]; then
        echo "camera: USB transfer error (simulated)" >&2
        exit 3
    fi
    if [ ! -f "$d/led" ] || [ ! -f "$d/rotary" ]; then
        echo "camera: capture before the LED and the table were set" >&2
        exit 5
    fi
    led=$(cat "$d/led")
    rot=$(cat "$d/rotary")
    if [ -n "${FAKE_RIG_BAD_IMAGE:-}" ]; then
        echo "not an image" >"$out"
        exit 0
    fi
    src=$(printf '%s/frame_%04d.png' "$FAKE_RIG_SOURCE" $((rot * FAKE_RIG_LEDS + led)))
    cp "$src" "$out"
    log "capture led=$led rotary=$rot"
    ;;
teardown)
    log "teardown"
    ;;
*)
    echo "fake-rig: unknown command $cmd" >&2
    exit 2
    ;;
esac
