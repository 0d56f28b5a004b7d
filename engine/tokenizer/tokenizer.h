// SentencePiece BPE tokenizer (our own reader and encoder of `tokenizer.model`) and the OpenVLA
// prompt builder (openvla-spec.md §5).
//
// Why not libsentencepiece: Debian's build embeds its own protobuf runtime, which aborts the
// process when the server's protobuf (for gRPC) is loaded too. The encoder here implements the
// SentencePiece BPE algorithm (highest-score adjacent merge first, leftmost on ties, byte
// fallback for unknown characters) over the model's pieces; tests/engine check it against the
// library on many strings.
#pragma once

#include <memory>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "absl/status/statusor.h"

namespace vla::tokenizer {

class Tokenizer {
 public:
  // Loads a SentencePiece `tokenizer.model` (a serialized ModelProto of a BPE model).
  static absl::StatusOr<std::unique_ptr<Tokenizer>> FromFile(const std::string& path);
  static absl::StatusOr<std::unique_ptr<Tokenizer>> FromSerializedProto(std::string_view proto);

  // Token ids of `text` without BOS/EOS.
  absl::StatusOr<std::vector<int>> Encode(std::string_view text) const;
  std::string Decode(const std::vector<int>& ids) const;
  int PieceToId(std::string_view piece) const;  // -1 when absent
  int vocab_size() const { return static_cast<int>(pieces_.size()); }
  int bos_id() const { return bos_id_; }

  // OpenVLA prompt ids: BOS + OpenVlaPromptText(instruction) encoded + the id of "▁" (29871 in
  // Llama-2) unless it is already last. InvalidArgument on an empty (or ASCII-whitespace-only)
  // instruction and on one that is not well-formed UTF-8 (the reference's Python str cannot
  // hold it, so there is no lower-case to match).
  absl::StatusOr<std::vector<int>> OpenVlaPromptIds(std::string_view instruction) const;

 private:
  enum class PieceType { kNormal = 1, kUnknown = 2, kControl = 3, kUserDefined = 4, kUnused = 5, kByte = 6 };
  struct Piece {
    std::string text;
    float score = 0;
    PieceType type = PieceType::kNormal;
  };
  Tokenizer() = default;
  absl::Status Parse(std::string_view proto);

  std::vector<Piece> pieces_;
  std::unordered_map<std::string, int> mergeable_;  // NORMAL / USER_DEFINED pieces
  std::unordered_map<std::string, int> all_;        // every piece
  int byte_ids_[256];
  bool byte_fallback_ = false;
  bool add_dummy_prefix_ = true;
  bool remove_extra_whitespaces_ = true;
  bool escape_whitespaces_ = true;
  int unk_id_ = 0, bos_id_ = 1, eos_id_ = 2;
  int space_piece_id_ = -1;
};

// The prompt text for an instruction: "In: What action should the robot take to {instruction}?
// \nOut:" with the instruction
//  * trimmed of surrounding ASCII whitespace (" \t\n\v\f\r"). The reference does NOT trim
//    (openvla-spec.md §5: the harnesses format `instruction.lower()` as is), so this is a known
//    deviation for instructions that start or end with whitespace, kept as the engine's existing
//    behaviour. Non-ASCII whitespace (U+00A0, U+3000, ...) is never trimmed.
//  * lower-cased exactly as Python 3's str.lower() (PythonLowerBytes in unicode_lower.h: full
//    Unicode case mapping, "İ" → "i̇", final sigma). Bytes that are not well-formed UTF-8 are kept
//    as they are (OpenVlaPromptIds rejects such instructions).
std::string OpenVlaPromptText(std::string_view instruction);

}  // namespace vla::tokenizer
