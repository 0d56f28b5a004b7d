#!/usr/bin/env bash
# Runs HERE (Debian bookworm, CUDA 13 toolkit, no GPU): builds everything the GPU machine runs
# and stages it in .gpu-stage/ (git-ignored), which the GPU call carries. See README.md here.
#
#   deploy/gpu/prepare.sh            # deps (once) + build-gpu/ + stage
#   deploy/gpu/prepare.sh --deps     # only the minimal OpenCV in .gpu-deps/
#   deploy/gpu/prepare.sh --stage    # only re-stage an existing build-gpu/
#
# Then, on the GPU machine (one call, carry=[".gpu-stage"]):
#   bash deploy/gpu/run-on-gpu.sh
#
# Environment: JOBS (default 2), CUDA_ARCHS (default "90a-real;90-virtual": sm_90a machine code
# plus compute_90 PTX), BUILD_DIR (default build-gpu). The build's absolute paths (tests read
# VLA_SOURCE_DIR / VLA_BINARY_DIR compiled in) are this checkout's; run-on-gpu.sh links that
# path to the checkout there.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
# What is built: the committed HEAD, checked out in a worktree of its own (SRC), so that
# uncommitted work in this checkout never travels in a binary; FROM_HEAD=0 builds the checkout.
FROM_HEAD=${FROM_HEAD:-1}
SRC="$ROOT"
if [[ "$FROM_HEAD" == 1 ]]; then
  SRC=/tmp/vla-gpu-src
  if [[ ! -e "$SRC/.git" ]]; then
    git worktree prune
    git worktree add --detach "$SRC" HEAD >/dev/null
  else
    git -C "$SRC" checkout -q --detach "$(git rev-parse HEAD)"
  fi
  echo "prepare.sh: building commit $(git rev-parse --short HEAD) from $SRC" >&2
fi
JOBS=${JOBS:-2}
CUDA_ARCHS=${CUDA_ARCHS:-"90a-real;90-virtual"}
BUILD_DIR=${BUILD_DIR:-build-gpu}
BUILD="$ROOT/$BUILD_DIR"
DEPS="$ROOT/.gpu-deps"      # sources and the minimal OpenCV (never carried)
STAGE="$ROOT/.gpu-stage"    # what travels: bundle.tar.xz + manifest
OCV="$DEPS/opencv"          # install prefix of the minimal OpenCV
MODE=${1:-all}

say() { echo "prepare.sh: $*" >&2; }

wait_for_other_builds() {
  # Two cores: never build while another build of this checkout runs (NO_WAIT=1: build anyway).
  [[ "${NO_WAIT:-0}" == 1 ]] && return 0
  while pgrep -f 'cmake --build' >/dev/null || pgrep -x ninja >/dev/null; do
    say "another build is running; waiting"
    sleep 20
  done
}

# The machine's own apt sources (whatever mirror /etc/apt names) with source packages added, in
# DIR/sources.list and DIR/sources.list.d: one-line "deb ..." entries gain a "deb-src ..." twin,
# deb822 .sources files list deb-src beside deb in their Types.
private_sources() {
  local dir=$1 f
  mkdir -p "$dir/sources.list.d"
  rm -f "$dir/sources.list.d"/*
  : >"$dir/sources.list"
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [[ -f "$f" ]] || continue
    sed -n 's/^[[:space:]]*deb[[:space:]]/deb-src /p' "$f" >>"$dir/sources.list"
  done
  for f in /etc/apt/sources.list.d/*.sources; do
    [[ -f "$f" ]] || continue
    sed 's/^Types:[[:space:]]*deb[[:space:]]*$/Types: deb deb-src/' "$f" \
      >"$dir/sources.list.d/$(basename "$f")"
  done
}

# --- 1. The minimal OpenCV ------------------------------------------------------------------
# Debian's libopencv-imgcodecs406 pulls GDAL, GDCM, OpenEXR, ... and videoio pulls FFmpeg and
# GStreamer: ~330 MB of shared libraries, far over the 64 MiB the GPU call can carry. The
# server and client need only core, imgproc, imgcodecs (PNG, JPEG) and videoio (its built-in
# MJPEG/AVI reader is enough), so OpenCV 4.6.0 (Debian's own source package, the same version
# the CPU build uses) is built here with every optional backend off.
build_opencv() {
  if [[ -f "$OCV/lib/libopencv_videoio.so" && -f "$OCV/include/opencv4/opencv2/core.hpp" ]]; then
    say "minimal OpenCV present in $OCV"
    return
  fi
  mkdir -p "$DEPS/src" "$DEPS/apt/lists/partial"
  local src
  src=$(ls -d "$DEPS"/src/opencv-4.6.0 2>/dev/null || true)
  if [[ -z "$src" ]]; then
    say "fetching Debian's opencv source package (apt-get source, private lists in $DEPS/apt)"
    private_sources "$DEPS/apt"
    local o=(-o "Dir::Etc::SourceList=$DEPS/apt/sources.list"
             -o "Dir::Etc::SourceParts=$DEPS/apt/sources.list.d"
             -o "Dir::State::Lists=$DEPS/apt/lists")
    apt-get "${o[@]}" update -qq
    (cd "$DEPS/src" && apt-get "${o[@]}" source --download-only opencv=4.6.0+dfsg-12 >/dev/null)
    tar -C "$DEPS/src" -xf "$DEPS"/src/opencv_4.6.0+dfsg.orig.tar.xz
    src="$DEPS/src/opencv-4.6.0"
  fi
  wait_for_other_builds
  say "building the minimal OpenCV (core, imgproc, imgcodecs: PNG+JPEG, videoio: no backends)"
  local t0=$SECONDS
  cmake -S "$src" -B "$DEPS/opencv-build" -G Ninja -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_INSTALL_PREFIX="$OCV" -DBUILD_SHARED_LIBS=ON \
    -DBUILD_LIST=core,imgproc,imgcodecs,videoio \
    -DBUILD_TESTS=OFF -DBUILD_PERF_TESTS=OFF -DBUILD_EXAMPLES=OFF -DBUILD_opencv_apps=OFF \
    -DBUILD_DOCS=OFF -DBUILD_JAVA=OFF -DBUILD_opencv_python2=OFF -DBUILD_opencv_python3=OFF \
    -DOPENCV_GENERATE_PKGCONFIG=OFF -DOPENCV_ENABLE_NONFREE=OFF \
    -DCPU_DISPATCH=AVX2 \
    -DWITH_PNG=ON -DWITH_JPEG=ON -DBUILD_PNG=OFF -DBUILD_JPEG=OFF -DBUILD_ZLIB=OFF \
    -DWITH_TIFF=OFF -DWITH_WEBP=OFF -DWITH_OPENJPEG=OFF -DWITH_JASPER=OFF -DWITH_OPENEXR=OFF \
    -DWITH_GDAL=OFF -DWITH_GDCM=OFF -DWITH_IMGCODEC_HDR=ON -DWITH_IMGCODEC_PXM=ON \
    -DWITH_FFMPEG=OFF -DWITH_GSTREAMER=OFF -DWITH_V4L=OFF -DWITH_1394=OFF -DWITH_GPHOTO2=OFF \
    -DWITH_MSMF=OFF -DWITH_DSHOW=OFF -DWITH_AVFOUNDATION=OFF -DVIDEOIO_ENABLE_PLUGINS=OFF \
    -DWITH_GTK=OFF -DWITH_QT=OFF -DWITH_OPENGL=OFF -DWITH_VTK=OFF -DWITH_OPENCL=OFF \
    -DWITH_TBB=OFF -DWITH_OPENMP=OFF -DWITH_PTHREADS_PF=ON -DWITH_IPP=OFF -DWITH_ITT=OFF \
    -DWITH_LAPACK=OFF -DWITH_EIGEN=OFF -DWITH_PROTOBUF=OFF -DWITH_QUIRC=OFF -DWITH_ADE=OFF \
    -DWITH_VA=OFF -DWITH_VA_INTEL=OFF -DWITH_CUDA=OFF -DWITH_CAROTENE=OFF -DWITH_OPENVX=OFF \
    -DWITH_ONNX=OFF -DWITH_FLATBUFFERS=OFF -DCV_TRACE=OFF >"$DEPS/opencv-configure.log"
  cmake --build "$DEPS/opencv-build" -j "$JOBS" >"$DEPS/opencv-build.log"
  cmake --install "$DEPS/opencv-build" >/dev/null
  say "minimal OpenCV built in $((SECONDS - t0)) s"
}

# --- 2. build-gpu/ ------------------------------------------------------------------------------
configure_and_build() {
  wait_for_other_builds
  local ocvlib="$OCV/lib"
  if [[ -f "$BUILD/CMakeCache.txt" ]] && ! grep -q "^CMAKE_HOME_DIRECTORY:INTERNAL=$SRC\$" "$BUILD/CMakeCache.txt"; then
    say "build-gpu was configured from another source tree: starting it afresh"
    rm -rf "$BUILD"
  fi
  cmake -S "$SRC" -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Release -DVLA_CUDA=ON \
    "-DCMAKE_CUDA_ARCHITECTURES=$CUDA_ARCHS" \
    -DOPENCV_INCLUDE_DIR="$OCV/include/opencv4" \
    -DOPENCV_core_LIB="$ocvlib/libopencv_core.so" \
    -DOPENCV_imgproc_LIB="$ocvlib/libopencv_imgproc.so" \
    -DOPENCV_imgcodecs_LIB="$ocvlib/libopencv_imgcodecs.so" \
    -DOPENCV_videoio_LIB="$ocvlib/libopencv_videoio.so" \
    >"$DEPS/build-gpu-configure.log" || {
      tail -n 40 "$DEPS/build-gpu-configure.log" >&2; return 1; }
  local t0=$SECONDS
  cmake --build "$BUILD" -j "$JOBS"
  say "build-gpu built in $((SECONDS - t0)) s"
}

# --- 3. The runtime closure and the stage -------------------------------------------------------
# Carried: every shared library our binaries load that the GPU machine does not have. Never
# carried: glibc's own libraries, libstdc++/libgcc_s (Ubuntu 24.04's are newer, hence
# compatible), and the CUDA driver/runtime/cuBLAS (the machine's 13.x; cuBLAS is ~700 MB).
# Everything else is carried even where the machine has a library of that soname (Ubuntu's
# build of it is not the one we linked and tested against; the whole closure is ~20 MB
# compressed). .gpu-probe/ldconfig.txt (the machine's `ldconfig -p`), when present, only
# annotates closure.txt; SKIP_PRESENT=1 leaves out what it lists.
NEVER_CARRY_RE='^(linux-vdso|ld-linux-x86-64|libc|libm|libdl|librt|libpthread|libresolv|libutil|libanl|libnsl|libstdc\+\+|libgcc_s|libcuda|libcudart|libcublas|libcublasLt|libnvidia-.*|libnvrtc.*|libnvJitLink)\.so'
SKIP_PRESENT=${SKIP_PRESENT:-0}

stage() {
  [[ -x "$BUILD/bin/vla-server" ]] || { say "no $BUILD/bin/vla-server: build first"; return 1; }
  local tmp="$DEPS/stage-tmp"
  rm -rf "$tmp" && mkdir -p "$tmp/$BUILD_DIR/lib"
  local probe="$ROOT/.gpu-probe/ldconfig.txt"
  local bins=()
  for f in "$BUILD"/bin/*; do
    [[ -f "$f" && -x "$f" ]] && file -b "$f" | grep -q ELF && bins+=("$f")
  done
  # Resolve every library the binaries load (ldd here, with build-gpu's RUNPATHs).
  local libs
  libs=$(for b in "${bins[@]}"; do ldd "$b"; done | awk '/=>/ && $3 ~ /^\// {print $1" "$3}' | sort -u)
  local carried=0 skipped_probe=0
  : >"$tmp/closure.txt"
  while read -r soname path; do
    [[ -z "$soname" ]] && continue
    if [[ "$soname" =~ $NEVER_CARRY_RE ]]; then
      echo "not carried (system/CUDA): $soname" >>"$tmp/closure.txt"; continue
    fi
    local there=""
    if [[ -f "$probe" ]] && awk -v s="$soname" '$1 == s {f = 1} END {exit !f}' "$probe"; then
      there=" (the GPU machine has one too)"
      if [[ "$SKIP_PRESENT" == 1 ]]; then
        echo "not carried (GPU machine has it): $soname" >>"$tmp/closure.txt"
        skipped_probe=$((skipped_probe + 1)); continue
      fi
    fi
    cp -L "$path" "$tmp/$BUILD_DIR/lib/$soname"
    echo "carried: $soname <- $path$there" >>"$tmp/closure.txt"
    carried=$((carried + 1))
  done <<<"$libs"
  # The CUDA runtime as a fallback only (run-on-gpu.sh uses it when the machine lacks it).
  mkdir -p "$tmp/$BUILD_DIR/lib-fallback"
  # (Only when the build links it dynamically; with CUDA::cudart_static there is none.)
  local p
  p=$(ldd "$BUILD/bin/vla-bench" | awk '$1 == "libcudart.so.13" {print $3}')
  if [[ -n "$p" ]]; then cp -L "$p" "$tmp/$BUILD_DIR/lib-fallback/libcudart.so.13"; fi
  mkdir -p "$tmp/$BUILD_DIR/bin"
  for b in "${bins[@]}"; do cp "$b" "$tmp/$BUILD_DIR/bin/"; done
  [[ -d "$BUILD/models" ]] && cp -r "$BUILD/models" "$tmp/$BUILD_DIR/"
  # Test data the build fetched (e.g. the Llama-2 tokenizer), if any.
  [[ -d "$BUILD/testdata" ]] && cp -r "$BUILD/testdata" "$tmp/$BUILD_DIR/"
  # The static-camera video of the policy e2e tests (Debian's opencv-doc, 8 MB; the GPU machine
  # has no such package): run-on-gpu.sh points VLA_VTEST_AVI at it.
  local vtest=/usr/share/doc/opencv-doc/examples/data/vtest.avi
  if [[ -f "$vtest" ]]; then mkdir -p "$tmp/$BUILD_DIR/data" && cp "$vtest" "$tmp/$BUILD_DIR/data/"; fi
  {
    echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname) ($(. /etc/os-release; echo "$PRETTY_NAME"), $(ldd --version | head -1))"
    echo "commit: $(git -C "$SRC" rev-parse HEAD) $(git -C "$SRC" diff --quiet HEAD && echo clean || echo '+ uncommitted changes')"
    echo "nvcc: $(/usr/local/cuda/bin/nvcc --version | tail -1)"
    echo "cuda archs: $CUDA_ARCHS"
    echo "source dir compiled in: $SRC"
    echo "probe: $([[ -f "$probe" ]] && echo "$probe (SKIP_PRESENT=$SKIP_PRESENT)" || echo "none")"
    echo "carried libraries: $carried (skipped as present there: $skipped_probe)"
  } >"$tmp/manifest.txt"
  (cd "$tmp" && find "$BUILD_DIR" -type f -printf '%s %p\n' | sort -k2 >>manifest.txt)
  cp "$tmp/closure.txt" "$tmp/$BUILD_DIR/closure.txt"
  cp "$tmp/manifest.txt" "$tmp/$BUILD_DIR/manifest.txt"
  rm -rf "$STAGE" && mkdir -p "$STAGE"
  say "compressing the stage (xz -T$JOBS)"
  tar -C "$tmp" -cf - "$BUILD_DIR" | xz -T"$JOBS" -6 >"$STAGE/bundle.tar.xz"
  cp "$tmp/manifest.txt" "$tmp/closure.txt" "$STAGE/"
  local raw stage_b tree_b
  raw=$(du -sb "$tmp/$BUILD_DIR" | cut -f1)
  stage_b=$(du -sb "$STAGE" | cut -f1)
  # What travels besides the carried folder: tracked + untracked-not-ignored files (+ shared/).
  tree_b=$( (git ls-files -z --cached --others --exclude-standard | xargs -0 -r du -cb 2>/dev/null \
            | awk '$2=="total"{s+=$1} END{print s+0}') )
  if [[ -d "$ROOT/shared" ]]; then tree_b=$((tree_b + $(du -sb "$ROOT/shared" | cut -f1))); fi
  {
    echo "sizes: bundle uncompressed $raw B; stage (carried) $stage_b B; tree $tree_b B;"
    echo "       total that travels $((stage_b + tree_b)) B of the 67108864 B limit"
  } | tee -a "$STAGE/manifest.txt" >&2
  if (( stage_b + tree_b > 67108864 )); then
    say "ERROR: over the 64 MiB limit"; return 1
  fi
}

ensure_ignored() {
  for d in .gpu-stage/ .gpu-deps/ .gpu-probe/; do
    git check-ignore -q "$d" || say "warning: $d is not git-ignored (add it to .gitignore)"
  done
}

ensure_ignored
case "$MODE" in
  --deps) build_opencv ;;
  --stage) stage ;;
  all) build_opencv; configure_and_build; stage ;;
  *) echo "usage: $0 [--deps|--stage]" >&2; exit 2 ;;
esac
say "done. GPU call: bash deploy/gpu/run-on-gpu.sh   with carry=[\".gpu-stage\"]"
