// The embedded tiny model (VLA_DEFAULT_MODEL_DIR, written by the build) in one Pipeline on the
// CPU backend with a 1 GiB KV budget, shared by the tests of a suite that run whole steps.
#pragma once

#include <gtest/gtest.h>

#include "engine/backend.h"
#include "engine/openvla/pipeline.h"

namespace vla::test {

// A suite's fixture base: pipe_ is the suite's pipeline in every test (made once per suite).
class TinyPipelineTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    openvla::PipelineOptions options;
    options.model_dir = VLA_DEFAULT_MODEL_DIR;
    options.kv_budget_bytes = 1LL << 30;
    auto pipeline = openvla::Pipeline::Create(options, MakeCpuBackend());
    ASSERT_TRUE(pipeline.ok()) << pipeline.status() << " (build the vla_tiny_model target)";
    pipe_ = pipeline->release();
  }
  static void TearDownTestSuite() {
    delete pipe_;
    pipe_ = nullptr;
  }
  void SetUp() override { ASSERT_NE(pipe_, nullptr); }

  inline static openvla::Pipeline* pipe_ = nullptr;
};

}  // namespace vla::test
