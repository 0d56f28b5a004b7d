#include "engine/backend.h"

#include "engine/core/check.h"

namespace vla {

void Backend::AttentionBatch(const Tensor& q, std::span<const int32_t> q_pos, const Tensor& k,
                             const Tensor& v, std::span<const uint8_t> key_visible,
                             const AttentionShape& shape, int64_t batch, const Tensor& out) {
  VLA_CHECK(batch > 0 && q.rows() % batch == 0 && k.rows() % batch == 0 &&
            v.rows() == k.rows() && out.rows() == q.rows());
  const int64_t tq = q.rows() / batch, tk = k.rows() / batch;
  for (int64_t b = 0; b < batch; ++b) {
    Attention(q.RowSlice(b * tq, (b + 1) * tq), q_pos, k.RowSlice(b * tk, (b + 1) * tk),
              v.RowSlice(b * tk, (b + 1) * tk), key_visible, shape,
              out.RowSlice(b * tq, (b + 1) * tq));
  }
}

}  // namespace vla
