#include "tools/lib/sentencepiece_model_proto.h"

#include <cstdint>
#include <cstring>

namespace vla::tools {
namespace {

// Protobuf wire types.
constexpr int kVarint = 0;
constexpr int kLengthDelimited = 2;
constexpr int kFixed32 = 5;

void PutVarint(uint64_t v, std::string* out) {
  while (v >= 0x80) {
    out->push_back(static_cast<char>((v & 0x7f) | 0x80));
    v >>= 7;
  }
  out->push_back(static_cast<char>(v));
}

void PutTag(int field, int wire_type, std::string* out) {
  PutVarint((static_cast<uint64_t>(field) << 3) | wire_type, out);
}

// int32/enum/bool fields: negative int32 values are sign-extended to 10 bytes, as protobuf does.
void PutInt(int field, int64_t v, std::string* out) {
  PutTag(field, kVarint, out);
  PutVarint(static_cast<uint64_t>(v), out);
}

void PutBytes(int field, const std::string& bytes, std::string* out) {
  PutTag(field, kLengthDelimited, out);
  PutVarint(bytes.size(), out);
  out->append(bytes);
}

void PutFloat(int field, float f, std::string* out) {
  PutTag(field, kFixed32, out);
  uint32_t u;
  std::memcpy(&u, &f, 4);
  for (int i = 0; i < 4; ++i) out->push_back(static_cast<char>((u >> (8 * i)) & 0xff));
}

// One ModelProto.pieces entry.
void PutPiece(const SpPiece& p, std::string* out) {
  std::string piece;
  PutBytes(1, p.piece, &piece);
  PutFloat(2, p.score, &piece);
  PutInt(3, static_cast<int>(p.type), &piece);
  PutBytes(1, piece, out);  // ModelProto.pieces
}

}  // namespace

std::string SerializeBpeModelProto(const SpModel& m) {
  std::string out;
  for (const SpPiece& p : m.pieces) PutPiece(p, &out);

  std::string trainer;
  PutInt(3, 2, &trainer);  // model_type = BPE
  PutInt(4, static_cast<int64_t>(m.pieces.size()), &trainer);
  PutInt(35, m.byte_fallback ? 1 : 0, &trainer);
  PutInt(40, m.unk_id, &trainer);
  PutInt(41, m.bos_id, &trainer);
  PutInt(42, m.eos_id, &trainer);
  PutInt(43, m.pad_id, &trainer);
  PutBytes(2, trainer, &out);  // ModelProto.trainer_spec

  std::string normalizer;
  PutBytes(1, m.normalizer_name, &normalizer);
  PutInt(3, m.add_dummy_prefix ? 1 : 0, &normalizer);
  PutInt(4, m.remove_extra_whitespaces ? 1 : 0, &normalizer);
  PutInt(5, m.escape_whitespaces ? 1 : 0, &normalizer);
  PutBytes(3, normalizer, &out);  // ModelProto.normalizer_spec
  return out;
}

std::string AppendPieces(std::string model_proto, const std::vector<SpPiece>& pieces,
                         int vocab_size) {
  for (const SpPiece& p : pieces) PutPiece(p, &model_proto);
  std::string trainer;
  PutInt(4, vocab_size, &trainer);
  PutBytes(2, trainer, &model_proto);  // merged into ModelProto.trainer_spec
  return model_proto;
}

}  // namespace vla::tools
