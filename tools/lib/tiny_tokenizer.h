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

// Llama-2's piece count, openvla-7b's action vocabulary (text vocab 32064 − pad_to_multiple_of 64).
inline constexpr int kLlama2TokenizerPieces = 32000;

// The training sentences, one per element; fixed, independent of any seed.
std::vector<std::string> TinyTokenizerCorpus();

// Trains the model and returns the serialized ModelProto (the bytes of `tokenizer.model`).
// Deterministic: the same bytes on every run (single-threaded training on a fixed corpus). Fails
// when training fails or the result lacks the "▁" piece the OpenVLA prompt ends with.
absl::StatusOr<std::string> TrainTinyTokenizer();

// The trained model padded to `pieces` pieces (>= kTinyTokenizerPieces): the ids from
// kTinyTokenizerPieces on are UNUSED pieces "<unused_ID>", which encoding never produces (the
// engine's tokenizer merges only NORMAL and USER_DEFINED pieces, and SentencePiece treats UNUSED
// ones alike), so every text encodes to the ids of the unpadded model. For a model directory at
// a larger vocabulary than the tiny one (the openvla-7b shapes with random weights, pieces =
// kLlama2TokenizerPieces): the action decoder maps the last 256 ids to bins and reads no piece
// text. InvalidArgument when `pieces` is below kTinyTokenizerPieces.
absl::StatusOr<std::string> PaddedTinyTokenizer(int pieces);

}  // namespace vla::tools
