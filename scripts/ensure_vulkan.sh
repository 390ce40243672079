#!/usr/bin/env bash
# Make sure SAPIEN (ManiSkill3's simulator) finds a Vulkan device; it needs one even for state observations.
# Debian 12's Mesa 22.3 lavapipe is refused by SAPIEN; Mesa >= 24.3 works, and Debian's bookworm-backports suite
# has it. As root this adds that suite, reusing the mirror already in this machine's apt sources, and installs the
# drivers; otherwise it prints the commands to run and fails.
set -euo pipefail
PYTHON=${1:-.venv/bin/python}

probe() {
  "$PYTHON" - <<'PY' >/dev/null 2>&1
import sapien
sapien.render.RenderSystem("cpu")  # raises "failed to find a rendering device" without a usable Vulkan driver
PY
}

if probe; then
  exit 0
fi

mirror=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
if [ -z "$mirror" ] && [ -f /etc/apt/sources.list ]; then
  mirror=$(awk '$1 == "deb" && $3 ~ /^bookworm$/ {print $2; exit}' /etc/apt/sources.list)
fi
suite_file=/etc/apt/sources.list.d/pgsim-bookworm-backports.sources
commands="printf 'Types: deb\\nURIs: ${mirror:-<your Debian mirror>}\\nSuites: bookworm-backports\\nComponents: main\\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\\n' > $suite_file
apt-get update
apt-get install -y -t bookworm-backports mesa-vulkan-drivers libvulkan1"

if [ "$(id -u)" != "0" ] || [ -z "$mirror" ]; then
  echo "SAPIEN finds no Vulkan device. As root, run:" >&2
  echo "$commands" >&2
  exit 1
fi

echo "SAPIEN finds no Vulkan device: installing Mesa from bookworm-backports (mirror: $mirror)" >&2
printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
  "$mirror" > "$suite_file"
DEBIAN_FRONTEND=noninteractive apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
if ! probe; then
  echo "SAPIEN still finds no Vulkan device after installing mesa-vulkan-drivers from bookworm-backports" >&2
  exit 1
fi
