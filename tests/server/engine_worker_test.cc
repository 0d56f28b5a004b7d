// The engine worker's session bookkeeping around reuse, in process (no gRPC): a retried
// timestep, a step that fails in selection and a step the engine fails leave no stale state
// behind, every policy runs whole episodes, and a lost or full device (injected faults) is
// answered.
#include "server/engine_worker.h"
#include "tests/common/synthetic_rgb_frame.h"

#include <gtest/gtest.h>

#include <atomic>
#include <future>
#include <memory>
#include <string>
#include <vector>

#include "clients/synthetic_episode.h"
#include "engine/backend.h"
#include "engine/openvla/pipeline.h"

namespace vla::server {
namespace {

using selection::PolicyKind;

constexpr char kInstruction[] = "pick up the black bowl and place it on the plate";

using test::SyntheticRgbFrame;

template <typename T>
struct Pending {
  std::promise<absl::StatusOr<T>> promise;
  std::future<absl::StatusOr<T>> future = promise.get_future();
  EngineWorker::Callback<T> Callback() {
    return [this](absl::StatusOr<T> r) { promise.set_value(std::move(r)); };
  }
  absl::StatusOr<T> Get() { return future.get(); }
};

class EngineWorkerTest : public ::testing::Test {
 protected:
  void SetUp() override { ASSERT_NO_FATAL_FAILURE(MakeWorker(WorkerOptions{})); }
  void MakeWorker(const WorkerOptions& options) {
    worker_.reset();
    openvla::PipelineOptions o;
    o.model_dir = VLA_DEFAULT_MODEL_DIR;
    o.kv_budget_bytes = 1LL << 30;
    auto p = openvla::Pipeline::Create(o, MakeCpuBackend());
    ASSERT_TRUE(p.ok()) << p.status() << " (build the vla_tiny_model target)";
    worker_ = std::make_unique<EngineWorker>(options, std::move(*p), nullptr);
  }
  void TearDown() override { worker_.reset(); }

  EpisodeConfig Config(PolicyKind kind, const std::string& id) {
    EpisodeConfig c;
    c.instruction = kInstruction;
    c.unnorm_key = "bridge_orig";
    c.session_id = id;
    c.policy = kind;  // FastV / SparseVLM: in-step pruning, the service's default
    return c;
  }

  // Submits (does not wait).
  std::unique_ptr<Pending<StepReply>> Submit(const std::string& id, int t,
                                             openvla::RgbImage frame) {
    auto p = std::make_unique<Pending<StepReply>>();
    worker_->SubmitStep(id, t, std::move(frame), 0.0, EngineWorker::Clock::now(), p->Callback());
    return p;
  }
  absl::StatusOr<StepReply> Step(const std::string& id, int t, openvla::RgbImage frame) {
    return Submit(id, t, std::move(frame))->Get();
  }
  void Start(const EpisodeConfig& c) {
    Pending<StartReply> p;
    worker_->SubmitStart(c, p.Callback());
    absl::StatusOr<StartReply> r = p.Get();
    ASSERT_TRUE(r.ok()) << r.status();
  }

  std::unique_ptr<EngineWorker> worker_;
};

const std::string kA = "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa";
const std::string kB = "bbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbb";

void ExpectSameStep(const StepReply& a, const StepReply& b) {
  EXPECT_EQ(a.tokens, b.tokens);
  EXPECT_EQ(a.reused_indices, b.reused_indices);
  EXPECT_EQ(a.static_indices, b.static_indices);
  EXPECT_EQ(a.important_indices, b.important_indices);
  EXPECT_EQ(a.prefill_flops, b.prefill_flops);
}

TEST_F(EngineWorkerTest, RetryAndSelectionFailureLeaveTheSessionAsItWas) {
  worker_->Start();
  Start(Config(PolicyKind::kInfoEntropy, kA));
  Start(Config(PolicyKind::kInfoEntropy, kB));
  // B: the reference episode, straight through.
  std::vector<StepReply> ref;
  for (int t = 0; t < 4; ++t) {
    absl::StatusOr<StepReply> r = Step(kB, t, SyntheticRgbFrame(t));
    ASSERT_TRUE(r.ok()) << r.status();
    ref.push_back(*r);
  }
  EXPECT_GT(ref[2].reused, 0);
  // A: t = 1 retried with another frame; t = 2 first sent with a frame the selection rejects.
  ASSERT_TRUE(Step(kA, 0, SyntheticRgbFrame(0)).ok());
  absl::StatusOr<StepReply> a1 = Step(kA, 1, SyntheticRgbFrame(1));
  ASSERT_TRUE(a1.ok());
  absl::StatusOr<StepReply> retry = Step(kA, 1, SyntheticRgbFrame(40));
  ASSERT_TRUE(retry.ok());
  ExpectSameStep(*retry, *a1);
  absl::StatusOr<StepReply> bad = Step(kA, 2, SyntheticRgbFrame(2, 112));
  EXPECT_FALSE(bad.ok());
  EXPECT_NE(std::string(bad.status().message()).find("selection failed"), std::string::npos)
      << bad.status();
  for (int t = 2; t < 4; ++t) {
    absl::StatusOr<StepReply> r = Step(kA, t, SyntheticRgbFrame(t));
    ASSERT_TRUE(r.ok()) << r.status();
    SCOPED_TRACE("t=" + std::to_string(t));
    ExpectSameStep(*r, ref[t]);
  }
}

TEST_F(EngineWorkerTest, AStepTheEngineFailedIsFollowedByAFullStep) {
  // Queued before the worker starts, so the batches are known: [A0], [A1], [A2 + Predict].
  // The Predict's 112x112 frame passes selection (policy none) and fails the towers, so the
  // whole batch fails, A's step 2 with it, after the engine may have written A's cache.
  Pending<StartReply> started;
  worker_->SubmitStart(Config(PolicyKind::kInfoEntropy, kA), started.Callback());
  auto a0 = Submit(kA, 0, SyntheticRgbFrame(0));
  auto a1 = Submit(kA, 1, SyntheticRgbFrame(1));
  auto a2 = Submit(kA, 2, SyntheticRgbFrame(2));
  Pending<StepReply> predict;
  worker_->SubmitPredict(kInstruction, "bridge_orig", SyntheticRgbFrame(2, 112), 0.0,
                         EngineWorker::Clock::now(), predict.Callback());
  worker_->Start();
  ASSERT_TRUE(started.Get().ok());
  ASSERT_TRUE(a0->Get().ok());
  absl::StatusOr<StepReply> r1 = a1->Get();
  ASSERT_TRUE(r1.ok());
  EXPECT_GT(r1->reused, 0);
  EXPECT_FALSE(predict.Get().ok());
  absl::StatusOr<StepReply> failed = a2->Get();
  ASSERT_FALSE(failed.ok()) << "A's step 2 was expected to share the failing batch";

  // Step 2 again: a full prefill, the same tokens as a stateless Predict of that frame.
  absl::StatusOr<StepReply> r2 = Step(kA, 2, SyntheticRgbFrame(2));
  ASSERT_TRUE(r2.ok()) << r2.status();
  EXPECT_EQ(r2->reused, 0);
  EXPECT_EQ(r2->prefill_flops, r2->full_prefill_flops);
  Pending<StepReply> full;
  worker_->SubmitPredict(kInstruction, "bridge_orig", SyntheticRgbFrame(2), 0.0, EngineWorker::Clock::now(),
                         full.Callback());
  absl::StatusOr<StepReply> f = full.Get();
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(r2->tokens, f->tokens);
  // And reuse resumes.
  absl::StatusOr<StepReply> r3 = Step(kA, 3, SyntheticRgbFrame(3));
  ASSERT_TRUE(r3.ok());
  EXPECT_GT(r3->reused, 0);
}

TEST_F(EngineWorkerTest, EveryPolicyRunsAWholeEpisode) {
  worker_->Start();
  int i = 0;
  for (PolicyKind k : selection::kAllPolicyKinds) {
    SCOPED_TRACE(std::string(selection::PolicyName(k)));
    const std::string id = std::string(31, 'c') + static_cast<char>('0' + i++);
    Start(Config(k, id));
    for (int t = 0; t < 4; ++t) {
      absl::StatusOr<StepReply> r = Step(id, t, SyntheticRgbFrame(t));
      ASSERT_TRUE(r.ok()) << "t=" << t << ": " << r.status();
      EXPECT_EQ(r->reused + r->recomputed, 256);
      // In-step pruning (FastV, SparseVLM) drops tokens from step 0 on.
      const bool in_step = k == PolicyKind::kFastV || k == PolicyKind::kSparseVlm;
      if ((t == 0 && !in_step) || k == PolicyKind::kNone) EXPECT_EQ(r->reused, 0) << "t=" << t;
      if ((t > 0 || in_step) && k != PolicyKind::kNone) EXPECT_GT(r->reused, 0) << "t=" << t;
    }
    Pending<EndReply> end;
    worker_->SubmitEnd(id, end.Callback());
    absl::StatusOr<EndReply> e = end.Get();
    ASSERT_TRUE(e.ok());
    EXPECT_EQ(e->steps, 4);
  }
}

TEST_F(EngineWorkerTest, ALostDeviceFailsItsStepAndEveryJobAfterIt) {
  WorkerOptions options;
  options.inject_fault = FaultInjection{InjectedFault::kDeviceLost, 1};
  ASSERT_NO_FATAL_FAILURE(MakeWorker(options));
  std::atomic<int> handler_calls{0};
  worker_->OnDeviceLost([&] { ++handler_calls; });
  worker_->Start();
  Start(Config(PolicyKind::kInfoEntropy, kA));
  ASSERT_TRUE(Step(kA, 0, SyntheticRgbFrame(0)).ok());
  EXPECT_FALSE(worker_->device_lost());
  // One Step batch has run: the fault is injected before the next job, which meets it.
  absl::StatusOr<StepReply> r = Step(kA, 1, SyntheticRgbFrame(1));
  ASSERT_FALSE(r.ok());
  EXPECT_TRUE(IsDeviceLost(r.status())) << r.status();
  EXPECT_EQ(r.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_TRUE(worker_->device_lost());
  EXPECT_EQ(handler_calls.load(), 1);
  absl::StatusOr<StepReply> after = Step(kA, 2, SyntheticRgbFrame(2));
  EXPECT_EQ(after.status().code(), absl::StatusCode::kUnavailable) << after.status();
  Pending<StartReply> start;
  worker_->SubmitStart(Config(PolicyKind::kNone, kB), start.Callback());
  EXPECT_EQ(start.Get().status().code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(handler_calls.load(), 1);
}

TEST_F(EngineWorkerTest, AFullDeviceFailsOneStartWithResourceExhausted) {
  WorkerOptions options;
  options.inject_fault = FaultInjection{InjectedFault::kOutOfMemory, 0};
  ASSERT_NO_FATAL_FAILURE(MakeWorker(options));
  worker_->Start();
  Pending<StartReply> full;
  worker_->SubmitStart(Config(PolicyKind::kInfoEntropy, kA), full.Callback());
  EXPECT_EQ(full.Get().status().code(), absl::StatusCode::kResourceExhausted);
  Start(Config(PolicyKind::kInfoEntropy, kA));
  EXPECT_TRUE(Step(kA, 0, SyntheticRgbFrame(0)).ok());
  EXPECT_FALSE(worker_->device_lost());
}

TEST(FaultInjectionSpecTest, KindAndStepCount) {
  absl::StatusOr<FaultInjection> f = ParseFaultInjection("device_lost@3");
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ(f->fault, InjectedFault::kDeviceLost);
  EXPECT_EQ(f->after_steps, 3);
  f = ParseFaultInjection("out_of_memory");
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ(f->fault, InjectedFault::kOutOfMemory);
  EXPECT_EQ(f->after_steps, 0);
  for (const char* bad : {"", "device_lost@", "device_lost@-1", "device_lost@x", "oom@1"}) {
    EXPECT_EQ(ParseFaultInjection(bad).status().code(), absl::StatusCode::kInvalidArgument)
        << bad;
  }
}

}  // namespace
}  // namespace vla::server
