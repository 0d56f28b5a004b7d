// Exactness of token reuse over whole episodes, through the server's own planning code
// (episode/step_planner.h: the code the episode table runs) and the real engine on the embedded
// tiny model:
//   - reuse off is a full recompute, bit for bit (policy none, and every reuse policy when no
//     token is static);
//   - identical consecutive frames with reuse on give the full-recompute logits (<= 1e-5
//     relative);
//   - a reused token's K/V is exactly what the step that last computed it wrote, also after a
//     failed step (the next step recomputes everything);
//   - the FLOPs and per-layer row counts a step reports are those of its plan.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "clients/synthetic_episode.h"
#include "engine/backend.h"
#include "engine/openvla/model.h"
#include "engine/openvla/pipeline.h"
#include "selection/flops.h"
#include "selection/policy.h"
#include "episode/step_planner.h"
#include "tests/common/rel_diff.h"
#include "tests/common/synthetic_rgb_frame.h"
#include "tests/common/tiny_pipeline.h"

namespace vla::episode {
namespace {

using selection::PolicyKind;

constexpr char kInstruction[] = "pick up the black bowl and place it on the plate";
constexpr int kVisual = openvla::kNumVisualTokens;

using test::SyntheticRgbFrame;

using test::RelDiff;

class ReuseExactnessTest : public test::TinyPipelineTest {
 protected:

  struct Step {
    StepPlan plan;
    openvla::StepResult result;
  };

  // One episode: a session, its ReuseState and the server's planner.
  class Episode {
   public:
    Episode(EpisodeConfig config) : config_(std::move(config)) {
      auto s = pipe_->NewSession(kInstruction, "bridge_orig");
      EXPECT_TRUE(s.ok()) << s.status();
      if (s.ok()) session_ = std::move(*s);
    }
    openvla::Session& session() { return *session_; }
    ReuseState& state() { return state_; }
    PlanShape Shape() const {
      return {pipe_->info().llm_layers, session_->prompt_length - 1 - kVisual,
              pipe_->info().llm_hidden};
    }

    Step Run(const openvla::RgbImage& frame) {
      Step out;
      absl::StatusOr<StepPlan> plan = PlanStep(config_, state_, frame, Shape());
      EXPECT_TRUE(plan.ok()) << plan.status();
      if (!plan.ok()) return out;
      out.plan = *std::move(plan);
      openvla::StepInput in{session_.get(), &frame,
                            out.plan.reuse.empty() ? nullptr : &out.plan.reuse, &out.plan.capture};
      const absl::Status s = pipe_->Step(std::span<const openvla::StepInput>(&in, 1),
                                         std::span<openvla::StepResult>(&out.result, 1),
                                         /*keep_logits=*/true);
      EXPECT_TRUE(s.ok()) << s;
      CommitStep(out.plan, out.result.stats, frame, state_);
      return out;
    }

   private:
    EpisodeConfig config_;
    std::unique_ptr<openvla::Session> session_;
    ReuseState state_;
  };

  // A full prefill of `frame` in a fresh session.
  static openvla::StepResult FullRecompute(const openvla::RgbImage& frame) {
    auto s = pipe_->NewSession(kInstruction, "bridge_orig");
    EXPECT_TRUE(s.ok()) << s.status();
    openvla::StepInput in{s->get(), &frame, nullptr, nullptr};
    openvla::StepResult r;
    EXPECT_TRUE(pipe_
                    ->Step(std::span<const openvla::StepInput>(&in, 1),
                           std::span<openvla::StepResult>(&r, 1), /*keep_logits=*/true)
                    .ok());
    return r;
  }

  static EpisodeConfig Config(PolicyKind kind) {
    EpisodeConfig c;
    c.instruction = kInstruction;
    c.policy = kind;
    if (kind == PolicyKind::kFastV || kind == PolicyKind::kSparseVlm) {
      // The previous-step variant: the whole plan is known before the prefill.
      c.params.prune_attention = selection::PruneAttention::kPreviousStep;
    }
    return c;
  }

  // K and V of every layer at prompt positions [0, n), as host floats: [layer][K|V][n * kvd].
  static std::vector<std::vector<float>> Snapshot(openvla::Session& s) {
    std::vector<std::vector<float>> out;
    const kv_cache::KvCache& kv = *s.kv;
    for (int l = 0; l < kv.num_layers(); ++l) {
      for (const Tensor* t : {&kv.k(l), &kv.v(l)}) {
        const Tensor rows = t->RowSlice(0, s.prompt_length);
        std::vector<float> host(static_cast<size_t>(rows.numel()));
        EXPECT_TRUE(pipe_->model().backend()->Download(rows, host).ok());
        out.push_back(std::move(host));
      }
    }
    return out;
  }

};

constexpr PolicyKind kReusePolicies[] = {PolicyKind::kInfoEntropy, PolicyKind::kVisualEntropy,
                                         PolicyKind::kAttentionEntropy, PolicyKind::kStaticCombined,
                                         PolicyKind::kVlaCache};

TEST_F(ReuseExactnessTest, ReuseOffIsAFullRecomputeBitForBit) {
  std::vector<openvla::RgbImage> frames;
  std::vector<openvla::StepResult> full;
  for (int t = 0; t < 4; ++t) {
    frames.push_back(SyntheticRgbFrame(t));
    full.push_back(FullRecompute(frames.back()));
  }
  std::vector<EpisodeConfig> configs = {Config(PolicyKind::kNone)};
  for (PolicyKind k : kReusePolicies) {
    EpisodeConfig c = Config(k);
    c.params.max_static_tokens = 0;  // no token is static: nothing may be reused
    configs.push_back(c);
  }
  for (const EpisodeConfig& c : configs) {
    SCOPED_TRACE(std::string(selection::PolicyName(c.policy)));
    Episode e(c);
    for (size_t t = 0; t < frames.size(); ++t) {
      const Step s = e.Run(frames[t]);
      EXPECT_TRUE(s.plan.reuse.empty()) << "t=" << t;
      EXPECT_EQ(s.result.prefill_logits, full[t].prefill_logits) << "t=" << t << ": not bit-exact";
      EXPECT_EQ(s.result.tokens, full[t].tokens) << "t=" << t;
      EXPECT_EQ(s.result.prefill_flops, s.result.full_prefill_flops);
    }
  }
}

TEST_F(ReuseExactnessTest, IdenticalFramesWithReuseMatchAFullRecompute) {
  const openvla::RgbImage frame = SyntheticRgbFrame(5);
  const openvla::StepResult full = FullRecompute(frame);
  for (PolicyKind k : kReusePolicies) {
    SCOPED_TRACE(std::string(selection::PolicyName(k)));
    Episode e(Config(k));
    for (int t = 0; t < 4; ++t) {
      const Step s = e.Run(frame);
      const int reused = static_cast<int>(SkippedTokens(s.plan.plan).size());
      if (t == 0) {
        EXPECT_EQ(reused, 0);
      } else {
        // Every patch is static (capped at 130); what is not important is reused from some layer.
        EXPECT_GE(reused, 30) << "t=" << t << ": too little reuse to test anything";
      }
      EXPECT_LE(RelDiff(s.result.prefill_logits, full.prefill_logits), 1e-5) << "t=" << t;
      EXPECT_EQ(s.result.tokens, full.tokens) << "t=" << t;
    }
  }
}

TEST_F(ReuseExactnessTest, ReusedKeysAndValuesAreThoseTheirStepComputedAlsoAfterAFailure) {
  for (PolicyKind k : {PolicyKind::kInfoEntropy, PolicyKind::kVlaCache}) {
    SCOPED_TRACE(std::string(selection::PolicyName(k)));
    Episode e(Config(k));
    const int n = e.session().prompt_length;
    const int layers = pipe_->info().llm_layers;
    const size_t kvd = static_cast<size_t>(e.session().kv->k(0).cols());
    std::vector<std::vector<std::vector<float>>> snaps;  // after each completed step
    std::vector<std::vector<int>> origin(layers, std::vector<int>(n, -1));
    int checked = 0;
    int frame_index = 0;
    for (int t = 0; t < 7; ++t) {
      if (t == 4) {
        // A step the engine failed part-way: the cache may hold anything at any position.
        MarkStepFailed(e.state());
        const kv_cache::KvCache& kv = *e.session().kv;
        for (int l = 0; l < layers; l += 3) {
          std::vector<float> garbage(static_cast<size_t>(n) * kvd, 1e30f);
          ASSERT_TRUE(pipe_->model().backend()->Upload(garbage, kv.k(l).RowSlice(0, n)).ok());
        }
      }
      const openvla::RgbImage frame = SyntheticRgbFrame(frame_index++);
      const Step s = e.Run(frame);
      const selection::TokenPlan& plan = s.plan.plan;
      if (t == 0 || t == 4) {
        EXPECT_TRUE(s.plan.reuse.empty()) << "t=" << t << ": must be a full prefill";
        EXPECT_EQ(s.result.prefill_logits, FullRecompute(frame).prefill_logits) << "t=" << t;
      } else {
        EXPECT_GT(SkippedTokens(plan).size(), 0u) << "t=" << t;
      }
      const int step = static_cast<int>(snaps.size());
      for (int l = 0; l < layers; ++l) {
        for (int p = 0; p < n; ++p) {
          const bool visual = p >= 1 && p <= kVisual;
          const bool computed = !visual || plan.skip_from[p - 1] > l;
          if (computed) origin[l][p] = step;
        }
      }
      snaps.push_back(Snapshot(e.session()));
      for (int l = 0; l < layers; ++l) {
        for (int p = 0; p < n; ++p) {
          const int o = origin[l][p];
          ASSERT_GE(o, 0);
          if (o == step) continue;
          ++checked;
          for (int kv = 0; kv < 2; ++kv) {
            const std::vector<float>& now = snaps[step][2 * l + kv];
            const std::vector<float>& then = snaps[o][2 * l + kv];
            ASSERT_TRUE(std::equal(now.begin() + p * kvd, now.begin() + (p + 1) * kvd,
                                   then.begin() + p * kvd))
                << "t=" << t << " layer " << l << " position " << p << (kv ? " V" : " K")
                << " differs from what step " << o << " computed";
          }
        }
      }
    }
    EXPECT_GT(checked, 1000) << "too few reused entries to test anything";
  }
}

TEST_F(ReuseExactnessTest, ReportedFlopsAndRowsAreThoseOfThePlan) {
  const checkpoint::LlamaConfig& cfg = pipe_->model().config().text;
  for (PolicyKind k : selection::kAllPolicyKinds) {
    SCOPED_TRACE(std::string(selection::PolicyName(k)));
    Episode e(Config(k));
    const int n = e.session().prompt_length;
    int skipped_steps = 0;
    for (int t = 0; t < 4; ++t) {
      const Step s = e.Run(SyntheticRgbFrame(t));
      absl::StatusOr<std::vector<selection::LayerTokens>> work =
          selection::TokensPerLayer(s.plan.plan, n, cfg.num_hidden_layers);
      ASSERT_TRUE(work.ok()) << work.status();
      std::vector<int> rows;
      std::vector<double> pairs;
      for (const selection::LayerTokens& w : *work) {
        rows.push_back(static_cast<int>(w.queries));
        pairs.push_back(static_cast<double>(w.pairs));
      }
      EXPECT_EQ(s.result.tokens_per_layer, rows) << "t=" << t;
      EXPECT_DOUBLE_EQ(s.result.prefill_flops, openvla::PrefillFlops(cfg, rows, pairs))
          << "t=" << t;
      EXPECT_DOUBLE_EQ(s.result.full_prefill_flops, pipe_->FullPrefillFlops(n));
      const bool skips = !SkippedTokens(s.plan.plan).empty();
      if (skips) {
        ++skipped_steps;
        EXPECT_LT(s.result.prefill_flops, s.result.full_prefill_flops) << "t=" << t;
      } else {
        EXPECT_EQ(s.result.prefill_flops, s.result.full_prefill_flops) << "t=" << t;
      }
      if (t == 0 || k == PolicyKind::kNone) EXPECT_FALSE(skips) << "t=" << t;
    }
    if (k != PolicyKind::kNone) EXPECT_EQ(skipped_steps, 3) << "every step after the first";
  }
}

}  // namespace
}  // namespace vla::episode
