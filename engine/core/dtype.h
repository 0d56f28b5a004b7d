// Element types found in checkpoints and used by the backends, with bf16/fp16 conversion.
#pragma once

#include <cstdint>
#include <cstring>
#include <string_view>

#include "absl/status/statusor.h"

namespace vla {

enum class DType { kF32, kF16, kBF16, kF64, kI64, kI32, kU8, kBool };

// Size of one element in bytes.
size_t DTypeSize(DType t);
// Safetensors spelling ("F32", "BF16", ...).
const char* DTypeName(DType t);
absl::StatusOr<DType> ParseDType(std::string_view safetensors_name);

// bf16 <-> f32. The f32 → bf16 direction rounds to nearest even (NaN stays NaN).
inline float Bf16ToF32(uint16_t h) {
  uint32_t u = static_cast<uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
inline uint16_t F32ToBf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}
inline float RoundToBf16(float f) { return Bf16ToF32(F32ToBf16(f)); }

// IEEE half <-> f32 (round to nearest even).
float F16ToF32(uint16_t h);
uint16_t F32ToF16(float f);

}  // namespace vla
