#!/usr/bin/env bash
# The container image's staging step: the Dockerfile's build stage runs it after deploy/build.sh,
# and CI runs it on its own build (tests/deploy/test_deploy.py), then starts the staged server.
#
#   deploy/docker/stage.sh BUILD_DIR DEST
#
# Lays out, under DEST, what the runtime stage copies onto its root file system:
#   opt/vla/bin/{vla-server,vla-client,vla-health-probe}
#   opt/vla/models/openvla-tiny/     the embedded tiny model (the image's default --model)
#   opt/vla/runtime-packages.txt     the Debian packages owning the shared libraries the
#                                    binaries name (ldd, then dpkg -S), one a line, sorted
#   opt/vla/apt/{cuda-*.list,cuda-archive-keyring.gpg}
#                                    NVIDIA's apt source, when this system has it (the runtime
#                                    stage installs cuBLAS from it)
# Fails when a library a binary names (DT_NEEDED; "NOTFOUND:soname" when ldd finds none) belongs
# to no package — the runtime stage could not install it — except those whose path matches the
# regex VLA_STAGE_UNPACKAGED (for a toolkit installed outside apt, as CI's CUDA). The GPU driver's
# libcuda is no such library: the static cudart dlopens it, and the NVIDIA container runtime
# mounts the host's.
set -euo pipefail
say() { echo "stage.sh: $*" >&2; }
[[ $# -eq 2 ]] || { echo "usage: deploy/docker/stage.sh BUILD_DIR DEST" >&2; exit 2; }
BUILD=$1 DEST=$2
BINARIES=(vla-server vla-client vla-health-probe)
MODEL="$BUILD/models/openvla-tiny"
[[ -f "$MODEL/config.json" ]] || { say "no tiny model in $MODEL (build vla_tiny_model)"; exit 1; }

mkdir -p "$DEST/opt/vla/bin" "$DEST/opt/vla/models"
for b in "${BINARIES[@]}"; do
  [[ -x "$BUILD/bin/$b" ]] || { say "missing $BUILD/bin/$b"; exit 1; }
  install -m 0755 "$BUILD/bin/$b" "$DEST/opt/vla/bin/$b"
done
rm -rf "$DEST/opt/vla/models/openvla-tiny"
cp -r "$MODEL" "$DEST/opt/vla/models/openvla-tiny"

# The libraries the binaries name (DT_NEEDED) as ldd resolves them; apt brings their packages'
# own dependencies. libcuda is dlopen'ed by the static cudart, never named.
mapfile -t libs < <(for b in "${BINARIES[@]}"; do
  ldd "$BUILD/bin/$b" | awk -v needed=" $(objdump -p "$BUILD/bin/$b" | awk '$1 == "NEEDED" {printf "%s ", $2}')" \
    '$2 == "=>" && index(needed, " " $1 " ") { print ($3 ~ /^\// ? $3 : "NOTFOUND:" $1) }'
done | sort -u)
# Each library under every name dpkg may know it by: as printed, resolved, and both sides of the
# /lib <-> /usr/lib merge; then one dpkg-query call for all of them.
names() {
  local p
  for p in "$1" "$(readlink -f "$1")"; do
    echo "$p"
    case "$p" in /usr/lib/*) echo "${p#/usr}" ;; /lib/*) echo "/usr$p" ;; esac
  done
}
declare -A owner_of=()
while IFS= read -r line; do
  # "libfoo1:amd64: /usr/lib/x86_64-linux-gnu/libfoo.so.1" (diversions print other lines)
  [[ "$line" == *": /"* ]] || continue
  owner_of[${line#*: }]=$(echo "${line%%: /*}" | sed -E 's/:[a-z0-9_]+$//; s/,.*//')
done < <(for l in "${libs[@]}"; do names "$l"; done | sort -u | xargs dpkg-query -S 2>/dev/null || true)

declare -A packages=()
unowned=()
for lib in "${libs[@]}"; do
  pkg=""
  for n in $(names "$lib"); do
    [[ -n "${owner_of[$n]:-}" ]] && { pkg=${owner_of[$n]}; break; }
  done
  if [[ -n "$pkg" ]]; then
    packages[$pkg]=1
  elif [[ -n "${VLA_STAGE_UNPACKAGED:-}" && "$lib" =~ $VLA_STAGE_UNPACKAGED ]]; then
    say "skipping $lib: matches VLA_STAGE_UNPACKAGED"
  else
    unowned+=("$lib")
  fi
done
for lib in "${unowned[@]}"; do
  say "no Debian package owns $lib"
done
[[ ${#unowned[@]} -eq 0 ]] || exit 1
printf '%s\n' "${!packages[@]}" | sort >"$DEST/opt/vla/runtime-packages.txt"

mkdir -p "$DEST/opt/vla/apt"
for f in /etc/apt/sources.list.d/cuda-*.list /usr/share/keyrings/cuda-archive-keyring.gpg; do
  if [[ -f "$f" ]]; then cp "$f" "$DEST/opt/vla/apt/"; fi
done
say "staged ${#BINARIES[@]} binaries, the tiny model and $(wc -l <"$DEST/opt/vla/runtime-packages.txt") runtime packages in $DEST"
