// The strict tensor table of an OpenVLA checkpoint (openvla-spec.md §7.2): every tensor the
// forward reads, with its shape, and the tensors that are present in released checkpoints but
// unused (accepted and ignored). Anything else in a checkpoint is an error.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "engine/checkpoint/model_config.h"

namespace vla::checkpoint {

struct TensorSpec {
  std::string name;
  std::vector<int64_t> shape;
};

// Tensors the forward pass reads, in a stable order (DINO, SigLIP, projector, LLM).
std::vector<TensorSpec> RequiredTensors(const OpenVlaConfig& config);

// Tensors a checkpoint of this config may also hold that the forward does not read: the blocks
// after each tower's taken block, the towers' final `norm.*`, SigLIP's `attn_pool.*`.
// Shapes are those a timm tower of this config has.
std::vector<TensorSpec> UnusedTensors(const OpenVlaConfig& config);

}  // namespace vla::checkpoint
