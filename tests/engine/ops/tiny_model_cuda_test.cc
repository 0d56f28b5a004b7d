// The embedded tiny model (VLA_DEFAULT_MODEL_DIR, written by the build) on the CUDA backend
// against the CPU backend, and CUDA against itself where the CPU tests (tests/engine/
// model_batch_test.cc) show an equality: an empty plan is a null plan, reuse of an identical
// frame is a full recompute, a batch of 3 is three single calls, and decode passes replayed from
// captured CUDA graphs equal the same passes run op by op (bit for bit: the same kernels on the
// same values).
//
// Tolerances (RelErr, op_test_util.h):
// - CUDA vs CPU, kTolModel = 3e-2: every activation of the CUDA forward is bf16, so each of the
//   ~30 ops between the pixels and the logits adds up to 2^-8 relative; the errors partly cancel
//   (a CPU backend rounding every op's output to bf16 stays within 9e-3 here). The serving kernels
//   round at other points than the CPU reference does (the tensor-core attention rounds P to bf16
//   before P·V; the fused decode products never round the normed row): on an H100 (2026-12-21,
//   run-on-gpu.sh's model_kernels step) the decode logits moved by 2.04-2.25e-2 of max|logit| with
//   any one of the three kernel choices reverted to the landed kernel, by < 2e-2 with all three
//   reverted: an error spread over the kernels (≈ 4 bf16 steps at |logit| ≈ 2), none of them an
//   outlier, so the bound is 3e-2 — half the ~6e-2 by which reusing all 256 visual tokens of
//   another frame moves the logits (the guard cases below).
//   Token ids are compared where the CPU's top-2 logit gap exceeds 2 · kTolModel · max|logit|:
//   logits within the tolerance cannot swap such a pair, so a mismatch there is a bug.
// - CUDA vs CUDA, kTolSameBackend = 1e-2: the same ops on the same values, but GEMMs over
//   another number of rows (a batch, the rows a plan keeps) may pick other kernels and round
//   some bf16 outputs the other way. Wrong rows, positions or cached K/V move the logits by far
//   more, which the guard cases check: their difference must exceed kGuard = 3e-2 (reusing all
//   256 visual tokens of another frame moves the tiny model's logits by ~6e-2).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <functional>
#include <memory>
#include <random>
#include <span>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "engine/backend.h"
#include "engine/core/status_macros.h"
#include "engine/openvla/model.h"
#include "engine/openvla/pipeline.h"
#include "engine/openvla/preprocess.h"
#include "engine/openvla/reuse_plan.h"
#include "gtest/gtest.h"
#include "tests/common/random_rgb_image.h"
#include "tests/engine/ops/op_test_util.h"

namespace vla::ops_test {
namespace {

using openvla::AttentionCapture;
using openvla::AttentionStats;
using openvla::kActionTokens;
using openvla::kNumVisualTokens;
using openvla::Pipeline;
using openvla::ReusePlan;
using openvla::RgbImage;
using openvla::Session;

constexpr double kTolModel = 3e-2;
// Attention statistics (probabilities, their head means and entropies), kTolStats = 6e-2: a
// probability is exp of a score q·k·scale whose bf16 inputs (q, k rounded to 2^-8 relative, and
// carrying the activations' error from the layers before) move it by ≈ 2^-8 · |score| absolute,
// i.e. the probability by that much relative: 1–4 % for the scores of the 16-layer tiny model
// (measured on an H200, 2026-12-15: 3.4e-2 on the text→vision mean, 2.4e-2 on layer 1). A wrong
// mask, row or position moves them by O(1) (a masked key's probability is exactly 0).
constexpr double kTolStats = 6e-2;
constexpr double kTolSameBackend = 1e-2;
constexpr double kGuard = 3e-2;

using test::RandomImage;

ReusePlan Plan(int first, int last, int stop, uint8_t drop) {
  ReusePlan p;
  p.stop_layer.assign(kNumVisualTokens, openvla::kNeverStops);
  p.drop.assign(kNumVisualTokens, 0);
  for (int i = first; i <= last; ++i) {
    p.stop_layer[i] = stop;
    p.drop[i] = drop;
  }
  return p;
}

// One item of a step and what it produced.
struct Item {
  Session* session = nullptr;
  const RgbImage* image = nullptr;
  const ReusePlan* plan = nullptr;
  const AttentionCapture* capture = nullptr;
};
struct Trace {
  std::vector<float> visual;                      // projector output [256, hidden]
  std::vector<float> prefill_logits;              // last prompt row
  std::vector<std::vector<float>> decode_logits;  // kActionTokens - 1 decode passes
  std::vector<int> tokens;                        // argmax of every pass (prefill first)
  AttentionStats stats;
  std::vector<int> tokens_per_layer;
};

// EncodeImages → Prefill → kActionTokens - 1 Decode passes with logits, all items as one batch.
// Decode pass k of item i is fed forced[i][k] when `forced` is given (another run's tokens, so
// two runs decode the same sequence), else the item's own argmax.
absl::StatusOr<std::vector<Trace>> RunStep(Pipeline& p, std::span<const Item> items,
                                           const std::vector<std::vector<int>>* forced) {
  openvla::OpenVlaModel& m = p.model();
  Backend* b = m.backend();
  const size_t n = items.size();
  std::vector<std::vector<float>> pixels(n);
  std::vector<const std::vector<float>*> px(n);
  for (size_t i = 0; i < n; ++i) {
    ASSIGN_OR_RETURN(pixels[i], openvla::NormalizeForTowers(*items[i].image));
    px[i] = &pixels[i];
  }
  ASSIGN_OR_RETURN(Tensor visual, m.EncodeImages(px));
  RETURN_IF_ERROR(b->Synchronize());
  std::vector<float> visual_host(visual.numel());
  RETURN_IF_ERROR(b->Download(visual, visual_host));

  std::vector<Trace> out(n);
  std::vector<openvla::PrefillItem> pre(n);
  const int64_t per_image = visual.numel() / static_cast<int64_t>(n);
  for (size_t i = 0; i < n; ++i) {
    pre[i].kv = items[i].session->kv.get();
    pre[i].visual = visual.RowSlice(i * kNumVisualTokens, (i + 1) * kNumVisualTokens);
    pre[i].text_ids = items[i].session->prompt_ids;
    pre[i].plan = items[i].plan;
    pre[i].capture = items[i].capture;
    out[i].visual.assign(visual_host.begin() + i * per_image,
                         visual_host.begin() + (i + 1) * per_image);
  }
  RETURN_IF_ERROR(m.Prefill(pre));
  std::vector<openvla::DecodeItem> dec(n);
  for (size_t i = 0; i < n; ++i) {
    out[i].prefill_logits = std::move(pre[i].last_logits);
    out[i].tokens = {pre[i].next_token};
    out[i].stats = std::move(pre[i].stats);
    out[i].tokens_per_layer = std::move(pre[i].tokens_per_layer);
    dec[i].kv = pre[i].kv;
    dec[i].plan = items[i].plan;
    dec[i].want_logits = true;
  }
  for (int k = 0; k + 1 < kActionTokens; ++k) {
    for (size_t i = 0; i < n; ++i) {
      dec[i].token = forced != nullptr ? (*forced)[i][k] : out[i].tokens[k];
      dec[i].position = items[i].session->prompt_length + k;
    }
    RETURN_IF_ERROR(m.Decode(dec));
    for (size_t i = 0; i < n; ++i) {
      out[i].decode_logits.push_back(std::move(dec[i].logits));
      out[i].tokens.push_back(dec[i].next_token);
    }
  }
  RETURN_IF_ERROR(b->Synchronize());
  return out;
}

// The top logit beats the runner-up by more than 2 · tol · max|logit|.
bool ClearWinner(const std::vector<float>& logits, double tol) {
  if (logits.size() < 2) return true;
  std::vector<float> v = logits;
  std::partial_sort(v.begin(), v.begin() + 2, v.end(), std::greater<float>());
  double max_abs = 0;
  for (float x : logits) max_abs = std::max(max_abs, std::fabs(static_cast<double>(x)));
  return v[0] - v[1] > 2 * tol * max_abs;
}

// `got` (CUDA) against `want` (the reference) pass by pass: logits within `tol`, and the token
// of every pass whose reference logits have a clear winner. Returns the tokens compared.
int ExpectTracesAgree(const Trace& got, const Trace& want, double tol, const std::string& what) {
  const std::string why = absl::StrCat(" (tolerance ", tol, ")");
  EXPECT_TRUE(RelClose(got.visual, want.visual, 0, tol, what + ": projector output" + why));
  EXPECT_EQ(got.tokens_per_layer, want.tokens_per_layer) << what;
  int compared = 0;
  for (int k = 0; k < kActionTokens && k < static_cast<int>(want.tokens.size()); ++k) {
    const std::vector<float>& wl = k == 0 ? want.prefill_logits : want.decode_logits[k - 1];
    const std::vector<float>& gl = k == 0 ? got.prefill_logits : got.decode_logits[k - 1];
    const std::string pass = k == 0 ? "prefill" : absl::StrCat("decode pass ", k);
    EXPECT_TRUE(RelClose(gl, wl, 0, tol, absl::StrCat(what, ": ", pass, " logits", why)));
    if (ClearWinner(wl, tol)) {
      ++compared;
      EXPECT_EQ(got.tokens[k], want.tokens[k]) << what << ": " << pass << " token (clear winner)";
    }
  }
  return compared;
}

class ModelTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (CudaDeviceCount() == 0) {
      GTEST_SKIP() << "no CUDA device: CudaDeviceCount() == 0; the tiny-model CUDA-vs-CPU tests "
                      "need a GPU";
    }
    static Pipelines* pipes = CreatePipelines();
    if (!pipes->skip.empty()) GTEST_SKIP() << pipes->skip;
    ASSERT_TRUE(pipes->error.empty()) << pipes->error;
    cpu_ = pipes->cpu.get();
    cuda_ = pipes->cuda.get();
    cuda_eager_ = pipes->cuda_eager.get();
  }

  std::unique_ptr<Session> NewSession(Pipeline& p, const std::string& instruction) {
    auto s = p.NewSession(instruction, "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    return s.ok() ? std::move(*s) : nullptr;
  }

  Pipeline& cpu() { return *cpu_; }
  Pipeline& cuda() { return *cuda_; }
  // The CUDA backend with graph scopes off (CudaBackendOptions::max_graphs = 0).
  Pipeline& cuda_eager() { return *cuda_eager_; }

 private:
  struct Pipelines {
    std::unique_ptr<Pipeline> cpu, cuda, cuda_eager;
    std::string skip, error;
  };
  // VLA_TEST_CUDA_KERNELS (a diagnosis aid for deploy/gpu/run-on-gpu.sh: which kernel moves the
  // CUDA-vs-CPU error): comma-separated attention=tensor_core|tiled|per_row, split_decode=0|1,
  // fused_gemv=0|1 on top of the defaults. Unset: the defaults.
  static absl::StatusOr<CudaBackendOptions> KernelsFromEnv() {
    CudaBackendOptions options;
    const char* env = std::getenv("VLA_TEST_CUDA_KERNELS");
    if (env == nullptr || *env == 0) return options;
    for (absl::string_view item : absl::StrSplit(env, ',')) {
      if (item == "attention=tensor_core") {
        options.attention_kernel = CudaAttentionKernel::kTensorCore;
      } else if (item == "attention=tiled") {
        options.attention_kernel = CudaAttentionKernel::kTiled;
      } else if (item == "attention=per_row") {
        options.attention_kernel = CudaAttentionKernel::kPerRow;
      } else if (item == "split_decode=0" || item == "split_decode=1") {
        options.split_decode_attention = item.back() == '1';
      } else if (item == "fused_gemv=0" || item == "fused_gemv=1") {
        options.fused_gemv = item.back() == '1';
      } else {
        return absl::InvalidArgumentError(absl::StrCat("VLA_TEST_CUDA_KERNELS: '", item, "'"));
      }
    }
    return options;
  }
  static Pipelines* CreatePipelines() {
    auto* p = new Pipelines;
    absl::StatusOr<CudaBackendOptions> kernels = KernelsFromEnv();
    if (!kernels.ok()) {
      p->error = kernels.status().ToString();
      return p;
    }
    const std::string dir = VLA_DEFAULT_MODEL_DIR;
    if (!std::filesystem::exists(std::filesystem::path(dir) / "config.json")) {
      p->error =
          absl::StrCat("the tiny model is missing at ", dir, ": build the vla_tiny_model target");
      return p;
    }
    absl::StatusOr<std::unique_ptr<Backend>> cuda = MakeCudaBackend(0, *kernels);
    if (!cuda.ok()) {
      const std::string why = "MakeCudaBackend(0): " + cuda.status().ToString();
      if (absl::IsUnavailable(cuda.status())) {
        p->skip = "no CUDA device: " + why;
      } else {
        p->error = why;
      }
      return p;
    }
    CudaBackendOptions eager_options = *kernels;
    eager_options.max_graphs = 0;
    absl::StatusOr<std::unique_ptr<Backend>> eager = MakeCudaBackend(0, eager_options);
    if (!eager.ok()) {
      p->error = "MakeCudaBackend(0, max_graphs = 0): " + eager.status().ToString();
      return p;
    }
    openvla::PipelineOptions o;
    o.model_dir = dir;
    o.kv_budget_bytes = 256LL << 20;
    auto c = Pipeline::Create(o, MakeCpuBackend());
    auto g = Pipeline::Create(o, std::move(*cuda));
    auto e = Pipeline::Create(o, std::move(*eager));
    if (!c.ok() || !g.ok() || !e.ok()) {
      p->error = absl::StrCat("Pipeline::Create: cpu ", c.status().ToString(), ", cuda ",
                              g.status().ToString(), ", cuda (no graphs) ", e.status().ToString());
      return p;
    }
    p->cpu = std::move(*c);
    p->cuda = std::move(*g);
    p->cuda_eager = std::move(*e);
    return p;
  }

  Pipeline* cpu_ = nullptr;
  Pipeline* cuda_ = nullptr;
  Pipeline* cuda_eager_ = nullptr;
};

const char* const kPrompts[] = {"pick up the red cup", "open the top drawer slowly",
                                "put the spoon in the pot"};

TEST_F(ModelTest, CudaMatchesCpuOnFullSteps) {
  int compared = 0;
  for (int i = 0; i < 3; ++i) {
    const RgbImage im = RandomImage(100 + i);
    auto sc = NewSession(cpu(), kPrompts[i]), sg = NewSession(cuda(), kPrompts[i]);
    ASSERT_TRUE(sc && sg);
    const Item ic{sc.get(), &im}, ig{sg.get(), &im};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cpu(), {&ic, 1}, nullptr));
    std::vector<std::vector<int>> forced = {want[0].tokens};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), {&ig, 1}, &forced));
    compared += ExpectTracesAgree(got[0], want[0], kTolModel, kPrompts[i]);

    // Pipeline::Step (free-running greedy decode on CUDA) gives the CPU's tokens as long as the
    // CPU's logits had a clear winner at every pass so far.
    auto s2 = NewSession(cuda(), kPrompts[i]);
    openvla::StepInput in{s2.get(), &im, nullptr, nullptr};
    openvla::StepResult r;
    VLA_ASSERT_OK(cuda().Step({&in, 1}, {&r, 1}, /*keep_logits=*/true));
    for (int k = 0; k < kActionTokens; ++k) {
      const auto& wl = k == 0 ? want[0].prefill_logits : want[0].decode_logits[k - 1];
      if (!ClearWinner(wl, kTolModel)) break;
      EXPECT_EQ(r.tokens[k], want[0].tokens[k]) << kPrompts[i] << ": Pipeline::Step token " << k;
    }
  }
  EXPECT_GT(compared, 0) << "no pass had a clear winner: the token check compared nothing";
  std::printf("[ model    ] %d of %d tokens had a clear CPU winner and were compared\n", compared,
              3 * kActionTokens);
}

TEST_F(ModelTest, CudaMatchesCpuWithReuseAndDropPlans) {
  const RgbImage a = RandomImage(200), b = RandomImage(201);
  const ReusePlan reuse = Plan(10, 99, /*stop=*/1, /*drop=*/0);
  const ReusePlan drop = Plan(0, 127, /*stop=*/1, /*drop=*/1);
  auto sc = NewSession(cpu(), kPrompts[0]), sg = NewSession(cuda(), kPrompts[0]);
  ASSERT_TRUE(sc && sg);
  // Frame a in full, then frame b reusing frame a's K/V for 90 tokens.
  for (const ReusePlan* plan : {static_cast<const ReusePlan*>(nullptr), &reuse}) {
    const RgbImage* im = plan == nullptr ? &a : &b;
    const Item ic{sc.get(), im, plan}, ig{sg.get(), im, plan};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cpu(), {&ic, 1}, nullptr));
    std::vector<std::vector<int>> forced = {want[0].tokens};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), {&ig, 1}, &forced));
    ExpectTracesAgree(got[0], want[0], kTolModel, plan ? "reuse plan step" : "first step");
  }
  // A fresh session dropping 128 tokens from layer 1 (their layer-1 cache rows are never written).
  auto dc = NewSession(cpu(), kPrompts[1]), dg = NewSession(cuda(), kPrompts[1]);
  ASSERT_TRUE(dc && dg);
  const Item ic{dc.get(), &a, &drop}, ig{dg.get(), &a, &drop};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cpu(), {&ic, 1}, nullptr));
  std::vector<std::vector<int>> forced = {want[0].tokens};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), {&ig, 1}, &forced));
  ExpectTracesAgree(got[0], want[0], kTolModel, "drop plan on a fresh session");
}

TEST_F(ModelTest, CudaMatchesCpuOnAttentionStatistics) {
  const RgbImage a = RandomImage(300);
  AttentionCapture cap;
  cap.text_to_vision_mean = true;
  cap.layers = {0, 1};
  cap.layer_entropy = true;
  const ReusePlan drop = Plan(50, 80, /*stop=*/1, /*drop=*/1);
  auto sc = NewSession(cpu(), kPrompts[2]), sg = NewSession(cuda(), kPrompts[2]);
  ASSERT_TRUE(sc && sg);
  const Item ic{sc.get(), &a, &drop, &cap}, ig{sg.get(), &a, &drop, &cap};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cpu(), {&ic, 1}, nullptr));
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), {&ig, 1}, nullptr));
  const AttentionStats &g = got[0].stats, &w = want[0].stats;
  EXPECT_EQ(g.num_text, w.num_text);
  EXPECT_TRUE(RelClose(g.text_to_vision_mean, w.text_to_vision_mean, kNumVisualTokens, kTolStats,
                       "text->vision mean attention (tolerance 6e-2)"));
  ASSERT_EQ(g.layer_text_to_vision.size(), 2u);
  for (size_t l = 0; l < 2; ++l) {
    EXPECT_TRUE(RelClose(g.layer_text_to_vision[l], w.layer_text_to_vision[l], kNumVisualTokens,
                         kTolStats, absl::StrCat("layer ", l, " text->vision (tolerance 6e-2)")));
  }
  EXPECT_TRUE(
      RelClose(g.layer_entropy, w.layer_entropy, 0, kTolModel, "layer entropies (tolerance 3e-2)"));
}

TEST_F(ModelTest, EmptyPlanEqualsNullPlanBitForBitOnCuda) {
  // The same kernels on the same shapes: any difference means a nondeterministic kernel.
  const RgbImage a = RandomImage(400);
  const ReusePlan empty;
  auto s1 = NewSession(cuda(), kPrompts[0]), s2 = NewSession(cuda(), kPrompts[0]);
  ASSERT_TRUE(s1 && s2);
  const Item i1{s1.get(), &a, nullptr}, i2{s2.get(), &a, &empty};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> r1, RunStep(cuda(), {&i1, 1}, nullptr));
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> r2, RunStep(cuda(), {&i2, 1}, nullptr));
  EXPECT_EQ(r1[0].visual, r2[0].visual);
  EXPECT_EQ(r1[0].prefill_logits, r2[0].prefill_logits);
  EXPECT_EQ(r1[0].decode_logits, r2[0].decode_logits);
  EXPECT_EQ(r1[0].tokens, r2[0].tokens);
}

TEST_F(ModelTest, ReuseOnIdenticalFrameMatchesFullRecomputeOnCuda) {
  // Every visual token reused from layer 1 (the CPU test reuses 90: the equality holds for any
  // plan, and reusing all of them makes the guard below differ clearly).
  const RgbImage a = RandomImage(500), b = RandomImage(501);
  const ReusePlan plan = Plan(0, kNumVisualTokens - 1, /*stop=*/1, /*drop=*/0);
  auto s = NewSession(cuda(), kPrompts[2]), f = NewSession(cuda(), kPrompts[2]);
  ASSERT_TRUE(s && f);
  const Item first{s.get(), &a}, reused{s.get(), &a, &plan}, full{f.get(), &a};
  VLA_ASSERT_OK(RunStep(cuda(), {&first, 1}, nullptr).status());
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cuda(), {&full, 1}, nullptr));
  std::vector<std::vector<int>> forced = {want[0].tokens};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), {&reused, 1}, &forced));
  const int n = s->prompt_length;
  // Layer 0 computes every prompt row; from layer 1 on the 256 reused visual rows are skipped.
  std::vector<int> rows(want[0].tokens_per_layer.size(), n - kNumVisualTokens);
  ASSERT_FALSE(rows.empty());
  rows[0] = n;
  EXPECT_EQ(got[0].tokens_per_layer, rows);
  Trace expected = want[0];
  expected.tokens_per_layer = got[0].tokens_per_layer;  // fewer rows is the point
  ExpectTracesAgree(got[0], expected, kTolSameBackend,
                    "reuse of an identical frame vs full recompute on CUDA");

  // Guard: reusing another frame's K/V is visibly not a recompute.
  auto g = NewSession(cuda(), kPrompts[2]), h = NewSession(cuda(), kPrompts[2]);
  ASSERT_TRUE(g && h);
  const Item g0{g.get(), &a}, g1{g.get(), &b, &plan}, h0{h.get(), &b};
  VLA_ASSERT_OK(RunStep(cuda(), {&g0, 1}, nullptr).status());
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> stale, RunStep(cuda(), {&g1, 1}, nullptr));
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> fresh, RunStep(cuda(), {&h0, 1}, nullptr));
  EXPECT_GT(RelErr(stale[0].prefill_logits, fresh[0].prefill_logits), kGuard)
      << "reusing another frame's K/V should change the logits by more than the tolerance";
}

TEST_F(ModelTest, BatchOfThreeEqualsSinglesOnCuda) {
  const RgbImage im[3] = {RandomImage(600), RandomImage(601), RandomImage(602)};
  std::unique_ptr<Session> batch[3], single[3];
  for (int i = 0; i < 3; ++i) {
    batch[i] = NewSession(cuda(), kPrompts[i]);
    single[i] = NewSession(cuda(), kPrompts[i]);
    ASSERT_TRUE(batch[i] && single[i]);
  }
  ASSERT_NE(batch[0]->prompt_length, batch[1]->prompt_length) << "want prompts of other lengths";
  std::vector<Trace> want;
  std::vector<std::vector<int>> forced;
  for (int i = 0; i < 3; ++i) {
    const Item it{single[i].get(), &im[i]};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> r, RunStep(cuda(), {&it, 1}, nullptr));
    forced.push_back(r[0].tokens);
    want.push_back(std::move(r[0]));
  }
  const Item items[3] = {
      {batch[0].get(), &im[0]}, {batch[1].get(), &im[1]}, {batch[2].get(), &im[2]}};
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), items, &forced));
  ASSERT_EQ(got.size(), 3u);
  for (int i = 0; i < 3; ++i) {
    ExpectTracesAgree(got[i], want[i], kTolSameBackend,
                      absl::StrCat("item ", i, " of a batch of 3 vs alone on CUDA"));
  }
  // Guard: the items really differ, so a batch that mixed them up would fail above.
  EXPECT_GT(RelErr(want[0].prefill_logits, want[1].prefill_logits), kGuard);
  EXPECT_GT(RelErr(want[1].visual, want[2].visual), kGuard);
}

// Graph scopes: three steps of a batch (sessions of other prompt lengths, one dropping tokens so
// its passes carry key masks) on the graph-capturing backend equal the same steps on a backend
// without graphs, bit for bit; the passes were replayed from captured graphs, none aborted.
TEST_F(ModelTest, DecodeGraphReplayEqualsEagerOnCuda) {
  const ReusePlan drop = Plan(0, 127, /*stop=*/1, /*drop=*/1);
  const Backend::GraphStats before = cuda().model().backend()->graph_stats();
  std::unique_ptr<Session> g[3], e[3];
  for (int i = 0; i < 3; ++i) {
    g[i] = NewSession(cuda(), kPrompts[i]);
    e[i] = NewSession(cuda_eager(), kPrompts[i]);
    ASSERT_TRUE(g[i] && e[i]);
  }
  for (int step = 0; step < 3; ++step) {
    const RgbImage im[3] = {RandomImage(700 + 3 * step), RandomImage(701 + 3 * step),
                            RandomImage(702 + 3 * step)};
    const Item gi[3] = {{g[0].get(), &im[0]}, {g[1].get(), &im[1], &drop}, {g[2].get(), &im[2]}};
    const Item ei[3] = {{e[0].get(), &im[0]}, {e[1].get(), &im[1], &drop}, {e[2].get(), &im[2]}};
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> want, RunStep(cuda_eager(), ei, nullptr));
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<Trace> got, RunStep(cuda(), gi, nullptr));
    for (int i = 0; i < 3; ++i) {
      const std::string what = absl::StrCat("step ", step, " item ", i);
      EXPECT_EQ(got[i].tokens, want[i].tokens) << what;
      ASSERT_EQ(got[i].decode_logits.size(), want[i].decode_logits.size()) << what;
      for (size_t k = 0; k < want[i].decode_logits.size(); ++k) {
        EXPECT_EQ(got[i].decode_logits[k], want[i].decode_logits[k]) << what << " pass " << k;
      }
    }
  }
  const Backend::GraphStats after = cuda().model().backend()->graph_stats();
  EXPECT_GE(after.captures - before.captures, 1);
  EXPECT_GE(after.replays - before.replays, 10) << "18 passes of one structure: most replay";
  EXPECT_EQ(after.aborts, before.aborts);
  EXPECT_EQ(cuda_eager().model().backend()->graph_stats().captures, 0);
}

// A scope whose ops differ from its key's record (here: another tensor size) is ABORTED with
// nothing run, and the same ops without a scope still give the right result; the key is then
// recorded afresh, captured and replayed again. x += y goes through a temporary allocated inside
// the scope, so a replay that used stale addresses or skipped the staging would be wrong.
TEST_F(ModelTest, DivergedGraphScopeAbortsAndRecovers) {
  Backend* b = cuda().model().backend();
  const uint64_t key = 0x9e3779b97f4a7c15ull;
  const Backend::GraphStats before = b->graph_stats();
  VLA_ASSERT_OK_AND_ASSIGN(Tensor x64, b->Alloc(1, 64));
  VLA_ASSERT_OK_AND_ASSIGN(Tensor y64, b->Alloc(1, 64));
  VLA_ASSERT_OK_AND_ASSIGN(Tensor x96, b->Alloc(1, 96));
  VLA_ASSERT_OK_AND_ASSIGN(Tensor y96, b->Alloc(1, 96));
  // x = y (= value) through the scope; *aborted says whether the scope was aborted.
  auto run = [&](const Tensor& x, const Tensor& y, float value,
                 bool* aborted) -> absl::StatusOr<std::vector<float>> {
    const int64_t cols = x.cols();
    RETURN_IF_ERROR(b->Upload(std::vector<float>(cols, 0.f), x));
    RETURN_IF_ERROR(b->Upload(std::vector<float>(cols, value), y));
    const std::vector<int32_t> row = {0};
    auto ops = [&]() -> absl::Status {
      ASSIGN_OR_RETURN(Tensor tmp, b->Alloc(1, cols));
      b->GatherRows(y, row, tmp);
      b->Add(x, tmp);
      return absl::OkStatus();
    };
    *aborted = false;
    if (b->BeginGraph(key)) {
      const absl::Status s = ops();
      const absl::Status end = b->EndGraph();
      if (absl::IsAborted(end)) {
        *aborted = true;
        RETURN_IF_ERROR(ops());
      } else {
        RETURN_IF_ERROR(end);
        RETURN_IF_ERROR(s);
      }
    } else {
      return absl::InternalError("BeginGraph opened no scope on the CUDA backend");
    }
    std::vector<float> out(cols);
    RETURN_IF_ERROR(b->Download(x, out));
    return out;
  };
  bool aborted = false;
  for (int i = 0; i < 3; ++i) {  // record, capture, replay
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> out, run(x64, y64, 1.f + i, &aborted));
    EXPECT_FALSE(aborted) << "call " << i;
    EXPECT_EQ(out, std::vector<float>(64, 1.f + i)) << "call " << i;
  }
  VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> diverged, run(x96, y96, 5.f, &aborted));
  EXPECT_TRUE(aborted) << "a 96-column temporary where the capture had 64";
  EXPECT_EQ(diverged, std::vector<float>(96, 5.f));
  for (int i = 0; i < 3; ++i) {  // recorded afresh, captured, replayed
    VLA_ASSERT_OK_AND_ASSIGN(std::vector<float> out, run(x96, y96, 6.f + i, &aborted));
    EXPECT_FALSE(aborted) << "call " << i;
    EXPECT_EQ(out, std::vector<float>(96, 6.f + i)) << "call " << i;
  }
  const Backend::GraphStats after = b->graph_stats();
  EXPECT_EQ(after.captures - before.captures, 2);
  EXPECT_EQ(after.replays - before.replays, 2);
  EXPECT_EQ(after.aborts - before.aborts, 1);
}

}  // namespace
}  // namespace vla::ops_test
