#!/usr/bin/env bash
# Two test hosts on one machine (tests/bridge.rs): network namespaces joined by a veth pair,
# each command run in one of them with its own /dev/shm, iceoryx2 root (/tmp/iceoryx2) and
# finstack folder (/tmp/finstack) — private tmpfs in a private mount namespace — so nothing can
# cross through shared memory, only through the veth (or that namespace's own loopback).
#
#   tests/netns.sh up A B ADDR_A ADDR_B   create namespaces A and B, veth vA <-> vB, ADDR/24 each
#   tests/netns.sh exec A CMD [ARG...]    run CMD in A with private /dev/shm, /tmp/iceoryx2, /tmp/finstack
#   tests/netns.sh down A B               delete both (the veth goes with them)
set -euo pipefail
case "${1:-}" in
up)
  a=$2 b=$3 addr_a=$4 addr_b=$5
  ip netns add "$a"
  ip netns add "$b"
  ip link add "v$a" type veth peer name "v$b"
  ip link set "v$a" netns "$a"
  ip link set "v$b" netns "$b"
  ip -n "$a" addr add "$addr_a/24" dev "v$a"
  ip -n "$b" addr add "$addr_b/24" dev "v$b"
  for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
  ip -n "$a" link set "v$a" up
  ip -n "$b" link set "v$b" up
  ;;
exec)
  ns=$2
  shift 2
  mkdir -p /tmp/iceoryx2 /tmp/finstack
  exec ip netns exec "$ns" unshare --mount --propagation private -- sh -c '
    mount -t tmpfs -o mode=1777 tmpfs /dev/shm &&
    mount -t tmpfs -o mode=0755 tmpfs /tmp/iceoryx2 &&
    mount -t tmpfs -o mode=1777 tmpfs /tmp/finstack &&
    exec "$@"' sh "$@"
  ;;
down)
  ip netns del "$2" 2>/dev/null || true
  ip netns del "$3" 2>/dev/null || true
  ;;
*)
  echo "usage: $0 up A B ADDR_A ADDR_B | exec NS CMD... | down A B" >&2
  exit 2
  ;;
esac
