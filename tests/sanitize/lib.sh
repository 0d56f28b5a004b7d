# Sourced by tests/sanitize/run.sh and tests/fuzz/run.sh (from the repository root).
# vla_sanitizer_configure DIR MODE: configures DIR as a clang, CPU-only, -O0 -g sanitizer build
# (cmake/VlaSanitizers.cmake). MODE asan: AddressSanitizer + UndefinedBehaviorSanitizer and the
# libFuzzer targets (the fuzz run reuses the ASan build); tsan: ThreadSanitizer.
vla_sanitizer_configure() {
  local dir=$1 mode=$2 flags=()
  case $mode in
    asan) flags=(-DVLA_SANITIZE=address,undefined -DVLA_FUZZ=ON) ;;
    tsan) flags=(-DVLA_SANITIZE=thread -DVLA_FUZZ=OFF) ;;
    *) echo "vla_sanitizer_configure: unknown mode $mode" >&2; return 2 ;;
  esac
  mkdir -p "$dir"
  timeout 600 cmake -S . -B "$dir" -DCMAKE_BUILD_TYPE=Debug -DVLA_CUDA=OFF \
    -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++ "${flags[@]}" >"$dir/configure.log" 2>&1 \
    || { cat "$dir/configure.log"; return 1; }
}

# Runtime options: every report is fatal and names its stack; third-party false positives are
# suppressed by the documented files next to this one.
vla_sanitizer_env() {
  local here
  here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
  export ASAN_OPTIONS="detect_leaks=1:halt_on_error=1:abort_on_error=0:detect_stack_use_after_return=0"
  export LSAN_OPTIONS="suppressions=$here/lsan.supp:print_suppressions=0"
  export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1:suppressions=$here/ubsan.supp"
  # ignore_noninstrumented_modules: the libraries are Debian's, not built with TSan; the libc
  # calls they make (memcpy, epoll_wait, ...) are ordered by their own uninstrumented locks and
  # atomics (absl::Mutex, gRPC's), which TSan cannot see. This keeps TSan to our own code.
  export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:ignore_noninstrumented_modules=1:suppressions=$here/tsan.supp"
  # OpenBLAS's worker threads synchronise through its own uninstrumented spin loops, which TSan
  # cannot see (every GEMM would be reported as a race); on 2 cores they would only slow the
  # sanitizer runs down: one BLAS thread, ASan runs too.
  export OPENBLAS_NUM_THREADS=1
  # OpenCV's VideoCapture tries its gphoto2 backend on every file it opens, and libgphoto2's
  # camera autodetection (gp_camera_autodetect -> libusb_get_device_list, in a plugin it
  # dlopens and unloads) never frees the USB device lists: a leak in every test that opens a
  # video, and not ours. No test uses a camera; the backend is switched off.
  export OPENCV_VIDEOIO_PRIORITY_GPHOTO2=0
}
