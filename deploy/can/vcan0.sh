#!/bin/sh
# Create (up) or remove (down) a virtual CAN bus for bench tests; needs root and a kernel
# with the vcan module (not available on every CI kernel: the socketcan tests skip there).
#   deploy/can/vcan0.sh up [NAME]      default NAME vcan0
#   deploy/can/vcan0.sh down [NAME]
#   deploy/can/vcan0.sh status [NAME]
set -eu
action=${1:-up}
name=${2:-vcan0}
case "$action" in
  up)
    if ! ip link show dev "$name" >/dev/null 2>&1; then
      modprobe vcan 2>/dev/null || true
      ip link add dev "$name" type vcan
    fi
    ip link set dev "$name" up
    ip -details link show dev "$name"
    ;;
  down)
    if ip link show dev "$name" >/dev/null 2>&1; then
      ip link delete dev "$name"
    fi
    ;;
  status)
    ip -details -statistics link show dev "$name"
    ;;
  *)
    echo "usage: $0 up|down|status [NAME]" >&2
    exit 2
    ;;
esac
