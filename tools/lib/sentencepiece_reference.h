// The SentencePiece library's own encoder, behind a std-only interface, as the reference that
// tests compare vla::tokenizer::Tokenizer against. Tools and tests only: libsentencepiece embeds
// its own protobuf runtime, which must not be loaded into a process that also uses the system
// protobuf (the server), see engine/tokenizer/tokenizer.h.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace vla::tools {

class SentencePieceReference {
 public:
  static absl::StatusOr<std::unique_ptr<SentencePieceReference>> FromSerializedProto(
      const std::string& model_proto);
  ~SentencePieceReference();

  // Ids without BOS/EOS, as SentencePieceProcessor::Encode gives them.
  absl::StatusOr<std::vector<int>> Encode(const std::string& text) const;
  absl::StatusOr<std::string> Decode(const std::vector<int>& ids) const;
  int vocab_size() const;

 private:
  struct Impl;
  explicit SentencePieceReference(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace vla::tools
