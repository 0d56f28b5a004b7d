// The KV cache budget: PipelineOptions::kv_budget_bytes = 0 sizes it from what the backend can
// still allocate once the weights are loaded (Backend::AvailableMemoryBytes) less the reserve;
// a negative budget is refused. On the CPU the available memory is /proc/meminfo's MemAvailable
// (or the memory cgroup's room, when smaller).
#include <fstream>
#include <memory>
#include <sstream>
#include <string>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"
#include "tools/lib/tiny_model.h"
#include "gtest/gtest.h"
#include "tests/common/scoped_temp_dir.h"

namespace vla::openvla {
namespace {

int64_t MemAvailableBytes() {
  std::ifstream in("/proc/meminfo");
  std::string key, unit;
  int64_t kib = 0;
  while (in >> key >> kib >> unit) {
    if (key == "MemAvailable:") return kib * 1024;
  }
  return -1;
}

TEST(KvBudgetTest, AutoKeepsTheLargerOfTheReserveAndATenth) {
  EXPECT_EQ(AutoKvBudget(0), 0);
  EXPECT_EQ(AutoKvBudget(kAutoKvReserveBytes), 0);
  EXPECT_EQ(AutoKvBudget(kAutoKvReserveBytes + 1), 1);
  EXPECT_EQ(AutoKvBudget(10 * kAutoKvReserveBytes), 9 * kAutoKvReserveBytes);  // a tenth
  EXPECT_EQ(AutoKvBudget(80LL << 30), (80LL << 30) - (8LL << 30));             // an 80 GB card
  EXPECT_EQ(AutoKvBudget(20LL << 30), (20LL << 30) - kAutoKvReserveBytes);     // the reserve
}

TEST(KvBudgetTest, CpuAvailableMemoryIsMemAvailableOrLess) {
  std::unique_ptr<Backend> cpu = MakeCpuBackend();
  absl::StatusOr<int64_t> available = cpu->AvailableMemoryBytes();
  ASSERT_TRUE(available.ok()) << available.status();
  const int64_t meminfo = MemAvailableBytes();
  ASSERT_GT(meminfo, 0);
  EXPECT_GT(*available, 0);
  // Read at different moments: allow 256 MiB of drift either way.
  EXPECT_LE(*available, meminfo + (256LL << 20));
}

class KvBudgetPipelineTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::make_unique<vla::testing::ScopedTempDir>("kv_budget_test");
    ASSERT_TRUE(vla::tools::WriteTinyModel(dir_->path().string(), 3, 1).ok());
  }
  absl::StatusOr<std::unique_ptr<Pipeline>> Make(int64_t budget) {
    PipelineOptions o;
    o.model_dir = dir_->path().string();
    o.kv_budget_bytes = budget;
    return Pipeline::Create(o, MakeCpuBackend());
  }
  std::unique_ptr<vla::testing::ScopedTempDir> dir_;
};

TEST_F(KvBudgetPipelineTest, ExplicitBudgetIsKept) {
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(123LL << 20);
  ASSERT_TRUE(p.ok()) << p.status();
  EXPECT_EQ((*p)->kv_budget_bytes(), 123LL << 20);
}

TEST_F(KvBudgetPipelineTest, AutoBudgetIsAvailableMemoryLessTheReserve) {
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(0);
  if (!p.ok() && p.status().code() == absl::StatusCode::kResourceExhausted) {
    GTEST_SKIP() << "this machine has less than the reserve available: " << p.status();
  }
  ASSERT_TRUE(p.ok()) << p.status();
  absl::StatusOr<int64_t> after = MakeCpuBackend()->AvailableMemoryBytes();
  ASSERT_TRUE(after.ok());
  const int64_t budget = (*p)->kv_budget_bytes();
  EXPECT_GT(budget, 0);
  // AutoKvBudget of what was available then; memory moves a little between the two readings.
  EXPECT_NEAR(static_cast<double>(budget), static_cast<double>(AutoKvBudget(*after)),
              static_cast<double>(512LL << 20));
  // Sessions fit as the budget says: one acquire succeeds.
  absl::StatusOr<std::unique_ptr<Session>> s = (*p)->NewSession("pick up the block", "bridge_orig");
  EXPECT_TRUE(s.ok()) << s.status();
}

TEST_F(KvBudgetPipelineTest, NegativeBudgetIsRefused) {
  absl::StatusOr<std::unique_ptr<Pipeline>> p = Make(-1);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(p.status().message().find("0 = auto"), std::string::npos) << p.status();
}

}  // namespace
}  // namespace vla::openvla
