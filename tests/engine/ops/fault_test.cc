// Backend::InjectFault on the CUDA backend: kDeviceLost launches a kernel that traps, a real
// sticky device error, which must surface as DeviceLostError (IsDeviceLost) from every later
// reporting call; kOutOfMemory fails the next Alloc only. A sticky error ends the process's CUDA
// context, so that case runs in a child process of its own (a death test re-executing this
// binary) and reports through its exit code.
#include <cstdlib>

#include "engine/backend.h"
#include "gtest/gtest.h"

namespace vla {
namespace {

// Exit codes of the child: 0 when every expectation held, else the number of the first failed.
int DeviceLostChild() {
  auto be = MakeCudaBackend(0);
  if (!be.ok()) return 2;
  Backend& b = **be;
  auto before = b.Alloc(4, 8);
  if (!before.ok()) return 3;
  if (!b.InjectFault(InjectedFault::kDeviceLost).ok()) return 4;
  if (!IsDeviceLost(b.Synchronize())) return 5;
  if (!IsDeviceLost(b.Synchronize())) return 6;  // it stays
  if (!IsDeviceLost(b.Alloc(4, 8).status())) return 7;
  std::vector<float> host(32);
  if (!IsDeviceLost(b.Download(*before, host))) return 8;
  if (b.Synchronize().code() != absl::StatusCode::kUnavailable) return 9;
  return 0;
}

TEST(CudaFaultTest, TrappedKernelLosesTheDeviceForGood) {
  if (CudaDeviceCount() == 0) GTEST_SKIP() << "no CUDA device: nothing to fault";
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  EXPECT_EXIT(std::exit(DeviceLostChild()), ::testing::ExitedWithCode(0), "");
}

TEST(CudaFaultTest, OutOfMemoryFailsTheNextAllocOnly) {
  if (CudaDeviceCount() == 0) GTEST_SKIP() << "no CUDA device: nothing to fault";
  auto be = MakeCudaBackend(0);
  ASSERT_TRUE(be.ok()) << be.status();
  Backend& b = **be;
  ASSERT_TRUE(b.InjectFault(InjectedFault::kOutOfMemory).ok());
  EXPECT_EQ(b.Alloc(16, 16).status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_TRUE(b.Alloc(16, 16).ok());
  EXPECT_TRUE(b.Synchronize().ok());
}

}  // namespace
}  // namespace vla
