// Backend::InjectFault on the CPU backend and what the Pipeline makes of it: a lost device fails
// every later reporting call with DeviceLostError (IsDeviceLost, code UNAVAILABLE) and so every
// later Step; an out-of-memory fault fails the next allocation only, which for NewSession is the
// KV cache's (RESOURCE_EXHAUSTED), and the session after it is served.
#include <memory>
#include <span>
#include <vector>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

TEST(CpuFaultInjectionTest, DeviceLostStaysForEveryReportingCall) {
  std::unique_ptr<Backend> b = MakeCpuBackend();
  absl::StatusOr<Tensor> t = b->Alloc(2, 3);
  ASSERT_TRUE(t.ok());
  ASSERT_TRUE(b->InjectFault(InjectedFault::kDeviceLost).ok());
  for (int i = 0; i < 2; ++i) {
    const absl::Status s = b->Synchronize();
    EXPECT_TRUE(IsDeviceLost(s)) << s;
    EXPECT_EQ(s.code(), absl::StatusCode::kUnavailable);
  }
  EXPECT_TRUE(IsDeviceLost(b->Alloc(2, 3).status()));
  std::vector<float> host(6);
  EXPECT_TRUE(IsDeviceLost(b->Download(*t, host)));
  EXPECT_TRUE(IsDeviceLost(b->Upload(host, *t)));
  EXPECT_TRUE(IsDeviceLost(b->ArgmaxRows(*t, false).status()));
}

TEST(CpuFaultInjectionTest, OutOfMemoryFailsTheNextAllocOnly) {
  std::unique_ptr<Backend> b = MakeCpuBackend();
  ASSERT_TRUE(b->InjectFault(InjectedFault::kOutOfMemory).ok());
  EXPECT_EQ(b->Alloc(2, 3).status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_TRUE(b->Alloc(2, 3).ok());
  EXPECT_TRUE(b->Synchronize().ok());
}

TEST(CpuFaultInjectionTest, OtherStatusesAreNotDeviceLost) {
  EXPECT_FALSE(IsDeviceLost(absl::OkStatus()));
  EXPECT_FALSE(IsDeviceLost(absl::UnavailableError("device lost: spelled out, no payload")));
  EXPECT_TRUE(IsDeviceLost(DeviceLostError("x")));
}

class PipelineFaultTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::make_unique<vla::testing::ScopedTempDir>("pipeline_fault_test");
    ASSERT_TRUE(vla::tools::WriteTinyModel(dir_->path().string(), 5, 1).ok());
    PipelineOptions o;
    o.model_dir = dir_->path().string();
    o.kv_budget_bytes = 64LL << 20;
    auto p = Pipeline::Create(o, MakeCpuBackend());
    ASSERT_TRUE(p.ok()) << p.status();
    pipe_ = std::move(*p);
    frame_.width = frame_.height = 224;
    frame_.pixels.assign(224 * 224 * 3, 0);
    for (size_t i = 0; i < frame_.pixels.size(); ++i) frame_.pixels[i] = (i * 37) % 251;
  }
  absl::Status StepOnce(Session* s) {
    StepInput in{s, &frame_, nullptr, nullptr};
    StepResult r;
    return pipe_->Step(std::span<const StepInput>(&in, 1), std::span<StepResult>(&r, 1));
  }
  Backend& backend() { return *pipe_->model().backend(); }

  std::unique_ptr<vla::testing::ScopedTempDir> dir_;
  std::unique_ptr<Pipeline> pipe_;
  RgbImage frame_;
};

TEST_F(PipelineFaultTest, KvAllocationFailureRefusesThatSessionOnly) {
  ASSERT_TRUE(backend().InjectFault(InjectedFault::kOutOfMemory).ok());
  auto refused = pipe_->NewSession("pick up the cup", "bridge_orig");
  ASSERT_FALSE(refused.ok());
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kResourceExhausted) << refused.status();
  EXPECT_EQ(pipe_->kv_pool().used_bytes(), 0);  // the refused session holds no budget
  auto served = pipe_->NewSession("pick up the cup", "bridge_orig");
  ASSERT_TRUE(served.ok()) << served.status();
  EXPECT_TRUE(StepOnce(served->get()).ok());
}

TEST_F(PipelineFaultTest, DeviceLostFailsEveryLaterStep) {
  auto s = pipe_->NewSession("open the drawer", "bridge_orig");
  ASSERT_TRUE(s.ok()) << s.status();
  ASSERT_TRUE(StepOnce(s->get()).ok());
  ASSERT_TRUE(backend().InjectFault(InjectedFault::kDeviceLost).ok());
  for (int i = 0; i < 2; ++i) {
    const absl::Status st = StepOnce(s->get());
    EXPECT_TRUE(IsDeviceLost(st)) << st;
  }
}

}  // namespace
}  // namespace vla::openvla
