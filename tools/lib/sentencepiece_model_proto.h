// A hand-written encoder for the subset of SentencePiece's `ModelProto` (sentencepiece_model.proto,
// proto2) that a BPE tokenizer needs. No generated protobuf code is installed with the
// SentencePiece package, so the wire format is written directly:
//
//   ModelProto      pieces = 1 (repeated SentencePiece), trainer_spec = 2, normalizer_spec = 3
//   SentencePiece   piece = 1 (string), score = 2 (float), type = 3 (enum)
//   TrainerSpec     model_type = 3 (BPE = 2), vocab_size = 4, byte_fallback = 35,
//                   unk_id = 40, bos_id = 41, eos_id = 42, pad_id = 43
//   NormalizerSpec  name = 1, add_dummy_prefix = 3, remove_extra_whitespaces = 4,
//                   escape_whitespaces = 5
//
// The field numbers were checked against the descriptor of the model that
// `SentencePieceTrainer::Train` writes (protoc --decode_raw); tests load the result with
// `SentencePieceProcessor`.
#pragma once

#include <string>
#include <vector>

namespace vla::tools {

// ModelProto.SentencePiece.Type values.
enum class SpPieceType : int {
  kNormal = 1,
  kUnknown = 2,
  kControl = 3,
  kUserDefined = 4,
  kUnused = 5,
  kByte = 6,
};

struct SpPiece {
  std::string piece;  // UTF-8, non-empty; byte pieces are spelled "<0xAB>"
  float score = 0.0f;
  SpPieceType type = SpPieceType::kNormal;
};

// What the encoder writes. Every field is written explicitly (also when equal to the proto
// default) so the model does not depend on the reader's defaults.
struct SpModel {
  std::vector<SpPiece> pieces;  // piece id = index
  bool byte_fallback = true;
  int unk_id = 0;
  int bos_id = 1;
  int eos_id = 2;
  int pad_id = -1;
  std::string normalizer_name = "identity";
  bool add_dummy_prefix = true;
  bool remove_extra_whitespaces = false;
  bool escape_whitespaces = true;
};

// Serializes a BPE ModelProto (TrainerSpec.model_type = BPE, vocab_size = pieces.size()).
std::string SerializeBpeModelProto(const SpModel& model);

// `model_proto` (a serialized ModelProto) with `pieces` appended after its own pieces (their ids
// follow the existing ones) and TrainerSpec.vocab_size set to `vocab_size`; nothing else
// changes. Written by protobuf's merge rules rather than by re-encoding: a repeated field's
// entries concatenate in wire order wherever they occur, and a second occurrence of a singular
// message field (trainer_spec) is merged into the first, field by field.
std::string AppendPieces(std::string model_proto, const std::vector<SpPiece>& pieces,
                         int vocab_size);

}  // namespace vla::tools
