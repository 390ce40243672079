#!/usr/bin/env bash
# Sourced by scripts/ensure_*.sh: the one shape of "make sure Debian packages are installed".
#
#   apt_ensure "<what needs them>" "<probe command>" PACKAGE... [-- APT-GET INSTALL OPTION...]
#
# Does nothing when the probe succeeds. As root it installs the packages (no service starts while they install:
# policy-rc.d answers 101, unless a policy already exists), updating the package lists only when apt does not know
# a package yet or a stale list gives 404s, then runs the probe again. Otherwise it prints the command to run as
# root and fails.
apt_ensure() {
  local purpose=$1 probe=$2
  shift 2
  local packages=() options=()
  while [ $# -gt 0 ] && [ "$1" != "--" ]; do packages+=("$1"); shift; done
  [ "${1:-}" = "--" ] && shift
  options=("$@")

  if eval "$probe" >/dev/null 2>&1; then
    return 0
  fi
  local install="apt-get update && apt-get install -y --no-install-recommends ${options[*]} ${packages[*]}"
  if [ "$(id -u)" != "0" ]; then
    echo "${packages[*]} missing ($purpose needs it). As root, run:" >&2
    echo "  $install" >&2
    return 1
  fi
  echo "${packages[*]} missing ($purpose needs it): installing Debian's packages" >&2
  export DEBIAN_FRONTEND=noninteractive
  local policy=/usr/sbin/policy-rc.d made_policy=""
  if [ ! -e "$policy" ]; then
    printf '#!/bin/sh\nexit 101\n' > "$policy"
    chmod +x "$policy"
    made_policy=1
  fi
  local package known=1
  for package in "${packages[@]}"; do
    apt-cache show "$package" >/dev/null 2>&1 || known=""
  done
  [ -n "$known" ] || apt-get update -qq  # a fresh image has empty package lists
  if ! apt-get install -y -qq --no-install-recommends "${options[@]}" "${packages[@]}" >/dev/null; then
    apt-get update -qq  # stale lists give 404s for superseded package versions
    apt-get install -y -qq --no-install-recommends "${options[@]}" "${packages[@]}" >/dev/null || {
      [ -n "$made_policy" ] && rm -f "$policy"; return 1; }
  fi
  [ -n "$made_policy" ] && rm -f "$policy"
  if ! eval "$probe" >/dev/null 2>&1; then
    echo "apt-get installed ${packages[*]} but the check still fails: $probe" >&2
    return 1
  fi
}
