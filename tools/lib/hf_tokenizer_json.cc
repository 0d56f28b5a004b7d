#include "tools/lib/hf_tokenizer_json.h"

#include <map>
#include <nlohmann/json.hpp>
#include <unordered_map>
#include <vector>

#include "absl/strings/str_cat.h"
#include "tools/lib/sentencepiece_model_proto.h"

namespace vla::tools {
namespace {

using nlohmann::json;

constexpr char kSpace[] = "\xE2\x96\x81";  // "▁"

absl::Status Bad(std::string_view what) {
  return absl::InvalidArgumentError(
      absl::StrCat("tokenizer.json: ", absl::string_view(what.data(), what.size())));
}

bool IsBytePiece(const std::string& p) {
  if (p.size() != 6 || p.compare(0, 3, "<0x") != 0 || p[5] != '>') return false;
  for (int i = 3; i < 5; ++i) {
    const char c = p[i];
    if (!((c >= '0' && c <= '9') || (c >= 'A' && c <= 'F'))) return false;
  }
  return true;
}

// Number of UTF-8 code points (the encoder's initial symbols).
size_t CodePoints(const std::string& s) {
  size_t n = 0;
  for (unsigned char c : s) n += (c & 0xC0) != 0x80;
  return n;
}

const json* Get(const json& j, const char* key) {
  if (!j.is_object()) return nullptr;
  auto it = j.find(key);
  return it == j.end() ? nullptr : &*it;
}

bool IsString(const json* j, std::string_view value) {
  return j != nullptr && j->is_string() && j->get_ref<const std::string&>() == value;
}

// Accepts the two spellings of Llama's "prepend ▁ once, spaces → ▁" (see the header).
absl::Status CheckNormalization(const json& root) {
  const json* norm = Get(root, "normalizer");
  const json* pre = Get(root, "pre_tokenizer");
  const bool no_norm = norm == nullptr || norm->is_null();
  const bool no_pre = pre == nullptr || pre->is_null();
  if (!no_norm && no_pre) {
    const json* list = Get(*norm, "normalizers");
    if (!IsString(Get(*norm, "type"), "Sequence") || list == nullptr || !list->is_array() ||
        list->size() != 2) {
      return Bad("unsupported normalizer (expected Sequence[Prepend, Replace])");
    }
    const json& prepend = (*list)[0];
    const json& replace = (*list)[1];
    const json* pattern = Get(replace, "pattern");
    if (!IsString(Get(prepend, "type"), "Prepend") || !IsString(Get(prepend, "prepend"), kSpace) ||
        !IsString(Get(replace, "type"), "Replace") || pattern == nullptr ||
        !IsString(Get(*pattern, "String"), " ") || !IsString(Get(replace, "content"), kSpace)) {
      return Bad("unsupported normalizer (expected Prepend(\"▁\"), Replace(\" \" -> \"▁\"))");
    }
    return absl::OkStatus();
  }
  if (no_norm && !no_pre) {
    const json* split = Get(*pre, "split");
    const json* scheme = Get(*pre, "prepend_scheme");
    if (IsString(Get(*pre, "type"), "Metaspace") && IsString(Get(*pre, "replacement"), kSpace) &&
        split != nullptr && split->is_boolean() && !split->get<bool>() &&
        (IsString(scheme, "first") || IsString(scheme, "always"))) {
      return absl::OkStatus();
    }
    return Bad("unsupported pre_tokenizer (expected Metaspace \"▁\", prepending, split false)");
  }
  return Bad("unsupported normalizer / pre_tokenizer combination");
}

}  // namespace

absl::StatusOr<std::string> SentencePieceModelFromHfTokenizerJson(std::string_view text,
                                                                  HfConversionReport* report) {
  const json root = json::parse(text.begin(), text.end(), nullptr, /*allow_exceptions=*/false);
  if (root.is_discarded() || !root.is_object()) return Bad("not valid JSON");
  const json* model = Get(root, "model");
  if (model == nullptr || !IsString(Get(*model, "type"), "BPE")) {
    return Bad("model.type is not \"BPE\"");
  }
  if (absl::Status s = CheckNormalization(root); !s.ok()) return s;

  // Vocabulary: dense ids.
  const json* vocab = Get(*model, "vocab");
  if (vocab == nullptr || !vocab->is_object() || vocab->empty()) return Bad("no model.vocab");
  const size_t n = vocab->size();
  std::vector<std::string> pieces(n);
  std::unordered_map<std::string, int> id_of;
  for (const auto& [piece, id] : vocab->items()) {
    if (!id.is_number_integer() || id.get<int64_t>() < 0 || id.get<int64_t>() >= (int64_t)n) {
      return Bad(absl::StrCat("model.vocab ids are not 0..", n - 1));
    }
    const int i = id.get<int>();
    if (!pieces[i].empty() || piece.empty()) return Bad(absl::StrCat("bad vocab entry for id ", i));
    pieces[i] = piece;
    id_of[piece] = i;
  }

  SpModel sp;
  sp.pieces.resize(n);
  const json* fallback = Get(*model, "byte_fallback");
  sp.byte_fallback = fallback != nullptr && fallback->is_boolean() && fallback->get<bool>();

  // Types.
  std::vector<SpPieceType> type(n, SpPieceType::kNormal);
  if (sp.byte_fallback) {
    for (size_t i = 0; i < n; ++i) {
      if (IsBytePiece(pieces[i])) type[i] = SpPieceType::kByte;
    }
  }
  int skipped = 0;
  if (const json* added = Get(root, "added_tokens"); added != nullptr && added->is_array()) {
    for (const json& t : *added) {
      const json* id = Get(t, "id");
      const json* content = Get(t, "content");
      if (id == nullptr || !id->is_number_integer() || content == nullptr ||
          !content->is_string()) {
        return Bad("malformed added_tokens entry");
      }
      const int64_t i = id->get<int64_t>();
      if (i < 0 || i >= static_cast<int64_t>(n)) {
        ++skipped;  // HF-only token (e.g. <PAD>); a SentencePiece model cannot hold it
        continue;
      }
      if (pieces[i] != content->get_ref<const std::string&>()) {
        return Bad(absl::StrCat("added token ", i, " does not match model.vocab"));
      }
      const json* special = Get(t, "special");
      type[i] = special != nullptr && special->is_boolean() && special->get<bool>()
                    ? SpPieceType::kControl
                    : SpPieceType::kUserDefined;
    }
  }
  const json* unk = Get(*model, "unk_token");
  if (unk == nullptr || !unk->is_string() || !id_of.count(unk->get<std::string>())) {
    return Bad("model.unk_token is not a piece");
  }
  sp.unk_id = id_of[unk->get<std::string>()];
  type[sp.unk_id] = SpPieceType::kUnknown;
  // SentencePieceProcessor finds BOS/EOS by their default piece names.
  if (pieces[sp.unk_id] != "<unk>" || !id_of.count("<s>") || !id_of.count("</s>")) {
    return Bad("special pieces must be <unk>, <s> and </s>");
  }
  sp.bos_id = id_of["<s>"];
  sp.eos_id = id_of["</s>"];
  type[sp.bos_id] = SpPieceType::kControl;
  type[sp.eos_id] = SpPieceType::kControl;
  sp.pad_id = -1;

  // Merge ranks → scores.
  const json* merges = Get(*model, "merges");
  if (merges == nullptr || !merges->is_array()) return Bad("no model.merges");
  struct Span {
    int64_t first = -1, last = -1, count = 0;
  };
  std::vector<Span> span(n);
  int64_t rank = 0;
  for (const json& m : *merges) {
    std::string left, right;
    if (m.is_string()) {
      const std::string& s = m.get_ref<const std::string&>();
      const size_t sep = s.find(' ');
      if (sep == std::string::npos || s.find(' ', sep + 1) != std::string::npos) {
        return Bad(absl::StrCat("merge ", rank, " is not \"a b\""));
      }
      left = s.substr(0, sep);
      right = s.substr(sep + 1);
    } else if (m.is_array() && m.size() == 2 && m[0].is_string() && m[1].is_string()) {
      left = m[0].get<std::string>();
      right = m[1].get<std::string>();
    } else {
      return Bad(absl::StrCat("merge ", rank, " is malformed"));
    }
    auto merged = id_of.find(left + right);
    if (!id_of.count(left) || !id_of.count(right) || merged == id_of.end()) {
      return Bad(absl::StrCat("merge ", rank, " refers to a missing piece"));
    }
    Span& sp_span = span[merged->second];
    if (sp_span.first < 0) sp_span.first = rank;
    sp_span.last = rank;
    ++sp_span.count;
    ++rank;
  }

  HfConversionReport r;
  r.pieces = static_cast<int>(n);
  r.merges = static_cast<int>(rank);
  r.skipped_added_tokens = skipped;
  for (size_t i = 0; i < n; ++i) {
    SpPiece& p = sp.pieces[i];
    p.piece = pieces[i];
    p.type = type[i];
    if (type[i] == SpPieceType::kNormal || type[i] == SpPieceType::kUserDefined) {
      if (span[i].first >= 0) {
        p.score = -static_cast<float>(span[i].first);
        ++r.merged_pieces;
        if (span[i].last - span[i].first + 1 != span[i].count) ++r.non_contiguous_pieces;
      } else {
        p.score = -static_cast<float>(rank + static_cast<int64_t>(i));
        if (type[i] == SpPieceType::kNormal && CodePoints(pieces[i]) > 1) ++r.unreachable_pieces;
      }
    } else {
      p.score = 0.0f;
    }
  }
  if (report != nullptr) *report = r;
  return SerializeBpeModelProto(sp);
}

}  // namespace vla::tools
