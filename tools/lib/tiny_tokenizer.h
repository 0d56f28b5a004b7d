// The tiny model's tokenizer: a SentencePiece BPE model trained, with the C++ trainer, on a fixed
// built-in corpus of robot instructions, with the Llama-2 tokenizer's settings (byte fallback,
// split digits, dummy prefix, identity normalization, no whitespace collapsing, unk 0 / bos 1 /
// eos 2, no pad piece). Like Llama-2 (32000 pieces, <PAD> = 32000, text vocab 32064), the text
// model's vocabulary is `kTinyTokenizerPieces + 1` (PAD = kTinyTokenizerPieces) rounded up to a
// multiple of 64, so the action decoder's vocabulary (text vocab − 64) is the piece count and the
// 256 action bins are the last 256 pieces.
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace vla::tools {

// Number of pieces of the trained model (a multiple of 64; bytes 3..258 lie below the action
// bins 768..1023).
inline constexpr int kTinyTokenizerPieces = 1024;

// The training sentences, one per element; fixed, independent of any seed.
std::vector<std::string> TinyTokenizerCorpus();

// Trains the model and returns the serialized ModelProto (the bytes of `tokenizer.model`).
// Deterministic: the same bytes on every run (single-threaded training on a fixed corpus). Fails
// when training fails or the result lacks the "▁" piece the OpenVLA prompt ends with.
absl::StatusOr<std::string> TrainTinyTokenizer();

}  // namespace vla::tools
