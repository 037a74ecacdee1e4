#!/usr/bin/env bash
# System packages the test suite uses beyond Python, from Debian's packages:
# chromium + chromium-driver (the web map's browser tests), nftables (link-loss
# emulation in the network-namespace fault tests where the kernel has no netem) and
# iproute2 (ip netns, tc). Idempotent and best effort: without root or apt-get the
# tests that need these skip with a stated reason.
set -uo pipefail
need=()
command -v chromium >/dev/null 2>&1 || need+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need+=(chromium-driver)
command -v nft >/dev/null 2>&1 || need+=(nftables)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "install_system_deps: not root or no apt-get; missing ${need[*]} (their tests will skip)" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -q >/dev/null && apt-get install -y -q --no-install-recommends "${need[@]}" fonts-dejavu-core >/dev/null \
  || echo "install_system_deps: could not install ${need[*]} (their tests will skip)" >&2
exit 0
