// Converts a Hugging Face `tokenizer.json` of a SentencePiece-style BPE tokenizer (Llama-2:
// BPE model with byte fallback, "▁" for spaces, a dummy "▁" prefix) into a SentencePiece
// `ModelProto` that `vla::tokenizer::Tokenizer` (SentencePieceProcessor) loads and that encodes
// like the Hugging Face tokenizer.
//
// Scores. SentencePiece's BPE encoder repeatedly merges the adjacent pair whose concatenation is
// a piece with the highest score (leftmost on ties); Hugging Face's merges the listed pair of
// lowest rank (leftmost on ties). A piece produced by merges of ranks r0 < r1 < ... gets score
// −r0, so that SentencePiece prefers exactly the pieces Hugging Face merges first. This is exact
// when every piece's merges are consecutive in the merges list, which holds for tokenizers
// exported from a SentencePiece model (transformers' converter emits all splits of one piece
// together, pieces by descending score); `HfConversionReport::non_contiguous_pieces` counts the
// pieces for which it does not. Pieces no merge produces (single characters) get scores below
// every merged piece; their score is never consulted by the encoder. Byte and control pieces
// score 0.
//
// Types. `model.unk_token` → UNKNOWN; `added_tokens` with `special` → CONTROL, without →
// USER_DEFINED; "<0xXX>" pieces → BYTE when `model.byte_fallback`; everything else NORMAL. Added
// tokens whose id lies outside `model.vocab` (e.g. OpenVLA's <PAD> = 32000) have no place in a
// SentencePiece model and are skipped (counted in the report).
#pragma once

#include <string>
#include <string_view>

#include "absl/status/statusor.h"

namespace vla::tools {

struct HfConversionReport {
  int pieces = 0;
  int merges = 0;
  int merged_pieces = 0;          // pieces produced by at least one merge
  int non_contiguous_pieces = 0;  // see above; 0 means the conversion is exact
  int unreachable_pieces = 0;     // multi-character NORMAL pieces no merge produces
  int skipped_added_tokens = 0;
};

// Returns the serialized ModelProto. Fails on anything other than a BPE model with dense ids
// 0..N−1, "<unk>"/"<s>"/"</s>" special pieces, and the Llama normalization: either the legacy
// normalizer Sequence[Prepend("▁"), Replace(" " → "▁")] with no pre-tokenizer, or no normalizer
// and a Metaspace pre-tokenizer ("▁", prepending, not splitting). Merges may be "a b" strings or
// ["a", "b"] pairs; each side and the concatenation must be pieces.
absl::StatusOr<std::string> SentencePieceModelFromHfTokenizerJson(
    std::string_view tokenizer_json, HfConversionReport* report = nullptr);

}  // namespace vla::tools
