#include "tools/lib/sentencepiece_reference.h"

// SentencePiece 0.1.97's header declares `namespace absl { using std::string_view; }`, which
// clashes with Debian's Abseil (ABSL_OPTION_USE_STD_STRING_VIEW 0: absl::string_view is its own
// class). Renaming the namespace for the include keeps the two apart; the library's symbols are
// unaffected because an alias does not enter mangled names (they say std::string_view).
#define absl vla_spm_absl
#include <sentencepiece_processor.h>
#undef absl

#include "absl/strings/str_cat.h"

namespace vla::tools {

struct SentencePieceReference::Impl {
  sentencepiece::SentencePieceProcessor sp;
};

SentencePieceReference::SentencePieceReference(std::unique_ptr<Impl> impl)
    : impl_(std::move(impl)) {}
SentencePieceReference::~SentencePieceReference() = default;

absl::StatusOr<std::unique_ptr<SentencePieceReference>> SentencePieceReference::FromSerializedProto(
    const std::string& model_proto) {
  auto impl = std::make_unique<Impl>();
  const sentencepiece::util::Status s = impl->sp.LoadFromSerializedProto(model_proto);
  if (!s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("libsentencepiece cannot load: ", s.ToString()));
  }
  return std::unique_ptr<SentencePieceReference>(new SentencePieceReference(std::move(impl)));
}

absl::StatusOr<std::vector<int>> SentencePieceReference::Encode(const std::string& text) const {
  std::vector<int> ids;
  const sentencepiece::util::Status s = impl_->sp.Encode(text, &ids);
  if (!s.ok()) return absl::InternalError(absl::StrCat("libsentencepiece: ", s.ToString()));
  return ids;
}

absl::StatusOr<std::string> SentencePieceReference::Decode(const std::vector<int>& ids) const {
  std::string out;
  const sentencepiece::util::Status s = impl_->sp.Decode(ids, &out);
  if (!s.ok()) return absl::InternalError(absl::StrCat("libsentencepiece: ", s.ToString()));
  return out;
}

int SentencePieceReference::vocab_size() const { return impl_->sp.GetPieceSize(); }

}  // namespace vla::tools
