#include "engine/tokenizer/tokenizer.h"

#include <cstring>
#include <fstream>
#include <queue>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "engine/core/status_macros.h"
#include "engine/tokenizer/unicode_lower.h"

namespace vla::tokenizer {
namespace {

constexpr std::string_view kSpacePiece = "\xE2\x96\x81";  // "▁"

// Minimal protobuf wire-format reader for the fields of sentencepiece's ModelProto we need.
class Wire {
 public:
  explicit Wire(std::string_view b) : b_(b) {}
  bool done() const { return p_ >= b_.size(); }
  absl::StatusOr<uint64_t> Varint() {
    uint64_t v = 0;
    for (int shift = 0; shift < 64; shift += 7) {
      if (p_ >= b_.size()) return absl::InvalidArgumentError("tokenizer.model: truncated varint");
      const uint8_t c = static_cast<uint8_t>(b_[p_++]);
      v |= static_cast<uint64_t>(c & 0x7f) << shift;
      if (!(c & 0x80)) return v;
    }
    return absl::InvalidArgumentError("tokenizer.model: varint too long");
  }
  absl::StatusOr<std::string_view> Bytes(size_t n) {
    if (n > b_.size() - p_) return absl::InvalidArgumentError("tokenizer.model: truncated field");
    std::string_view s = b_.substr(p_, n);
    p_ += n;
    return s;
  }
  // Reads one field: its number, wire type, and either the varint/fixed value or the bytes.
  struct Field {
    int number = 0;
    int wire = 0;
    uint64_t value = 0;
    std::string_view bytes;
  };
  absl::StatusOr<Field> Next() {
    Field f;
    ASSIGN_OR_RETURN(uint64_t key, Varint());
    f.number = static_cast<int>(key >> 3);
    f.wire = static_cast<int>(key & 7);
    switch (f.wire) {
      case 0: {
        ASSIGN_OR_RETURN(f.value, Varint());
        break;
      }
      case 1: {
        ASSIGN_OR_RETURN(std::string_view s, Bytes(8));
        std::memcpy(&f.value, s.data(), 8);
        break;
      }
      case 2: {
        ASSIGN_OR_RETURN(uint64_t n, Varint());
        ASSIGN_OR_RETURN(f.bytes, Bytes(n));
        break;
      }
      case 5: {
        ASSIGN_OR_RETURN(std::string_view s, Bytes(4));
        uint32_t v;
        std::memcpy(&v, s.data(), 4);
        f.value = v;
        break;
      }
      default:
        return absl::InvalidArgumentError(absl::StrCat("tokenizer.model: wire type ", f.wire));
    }
    return f;
  }

 private:
  std::string_view b_;
  size_t p_ = 0;
};

size_t Utf8Len(unsigned char c) {
  if (c < 0x80) return 1;
  if ((c >> 5) == 0x6) return 2;
  if ((c >> 4) == 0xE) return 3;
  if ((c >> 3) == 0x1E) return 4;
  return 1;  // invalid lead byte: one byte (it falls back to a byte piece)
}

// absl::StripAsciiWhitespace on a std::string_view (Debian's absl::string_view is its own type).
std::string_view TrimAsciiWhitespace(std::string_view s) {
  const auto space = [](char c) { return absl::ascii_isspace(static_cast<unsigned char>(c)); };
  while (!s.empty() && space(s.front())) s.remove_prefix(1);
  while (!s.empty() && space(s.back())) s.remove_suffix(1);
  return s;
}

}  // namespace

absl::StatusOr<std::unique_ptr<Tokenizer>> Tokenizer::FromFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open tokenizer ", path));
  std::stringstream ss;
  ss << in.rdbuf();
  return FromSerializedProto(ss.str());
}

absl::StatusOr<std::unique_ptr<Tokenizer>> Tokenizer::FromSerializedProto(std::string_view proto) {
  std::unique_ptr<Tokenizer> t(new Tokenizer());
  RETURN_IF_ERROR(t->Parse(proto));
  return t;
}

absl::Status Tokenizer::Parse(std::string_view proto) {
  Wire top(proto);
  int model_type = 1;  // UNIGRAM is the proto default
  bool has_charsmap = false;
  while (!top.done()) {
    ASSIGN_OR_RETURN(Wire::Field f, top.Next());
    if (f.number == 1 && f.wire == 2) {  // pieces
      Piece p;
      Wire w(f.bytes);
      while (!w.done()) {
        ASSIGN_OR_RETURN(Wire::Field g, w.Next());
        if (g.number == 1 && g.wire == 2) p.text = std::string(g.bytes);
        if (g.number == 2 && g.wire == 5) {
          const uint32_t bits = static_cast<uint32_t>(g.value);
          std::memcpy(&p.score, &bits, 4);
        }
        if (g.number == 3 && g.wire == 0) p.type = static_cast<PieceType>(g.value);
      }
      pieces_.push_back(std::move(p));
    } else if (f.number == 2 && f.wire == 2) {  // trainer_spec
      Wire w(f.bytes);
      while (!w.done()) {
        ASSIGN_OR_RETURN(Wire::Field g, w.Next());
        if (g.wire != 0) continue;
        if (g.number == 3) model_type = static_cast<int>(g.value);
        if (g.number == 35) byte_fallback_ = g.value != 0;
        if (g.number == 40) unk_id_ = static_cast<int>(static_cast<int32_t>(g.value));
        if (g.number == 41) bos_id_ = static_cast<int>(static_cast<int32_t>(g.value));
        if (g.number == 42) eos_id_ = static_cast<int>(static_cast<int32_t>(g.value));
      }
    } else if (f.number == 3 && f.wire == 2) {  // normalizer_spec
      Wire w(f.bytes);
      while (!w.done()) {
        ASSIGN_OR_RETURN(Wire::Field g, w.Next());
        if (g.number == 2 && g.wire == 2 && !g.bytes.empty()) has_charsmap = true;
        if (g.wire != 0) continue;
        if (g.number == 3) add_dummy_prefix_ = g.value != 0;
        if (g.number == 4) remove_extra_whitespaces_ = g.value != 0;
        if (g.number == 5) escape_whitespaces_ = g.value != 0;
      }
    }
  }
  if (model_type != 2) {
    return absl::InvalidArgumentError(
        absl::StrCat("tokenizer.model: model type ", model_type, " is not BPE (2)"));
  }
  if (has_charsmap) {
    return absl::InvalidArgumentError(
        "tokenizer.model: a precompiled normalization charsmap is not supported (use identity)");
  }
  if (pieces_.empty()) return absl::InvalidArgumentError("tokenizer.model: no pieces");
  std::fill(std::begin(byte_ids_), std::end(byte_ids_), -1);
  for (int i = 0; i < static_cast<int>(pieces_.size()); ++i) {
    const Piece& p = pieces_[i];
    all_.emplace(p.text, i);
    if (p.type == PieceType::kNormal || p.type == PieceType::kUserDefined) mergeable_.emplace(p.text, i);
    if (p.type == PieceType::kByte && p.text.size() == 6 && p.text.rfind("<0x", 0) == 0) {
      byte_ids_[std::stoi(p.text.substr(3, 2), nullptr, 16)] = i;
    }
  }
  for (int id : {unk_id_, bos_id_}) {
    if (id < 0 || id >= vocab_size()) {
      return absl::InvalidArgumentError("tokenizer.model: unk/bos id outside the vocabulary");
    }
  }
  if (byte_fallback_) {
    for (int b = 0; b < 256; ++b) {
      if (byte_ids_[b] < 0) return absl::InvalidArgumentError("tokenizer.model: byte pieces missing");
    }
  }
  auto it = mergeable_.find(std::string(kSpacePiece));
  space_piece_id_ = it == mergeable_.end() ? -1 : it->second;
  return absl::OkStatus();
}

absl::StatusOr<std::vector<int>> Tokenizer::Encode(std::string_view input) const {
  // Normalise: optional whitespace clean-up, dummy prefix, spaces → "▁".
  std::string text(input);
  if (remove_extra_whitespaces_) {
    std::string out;
    bool prev_space = true;
    for (char c : text) {
      if (c == ' ') {
        if (!prev_space) out += c;
        prev_space = true;
      } else {
        out += c;
        prev_space = false;
      }
    }
    while (!out.empty() && out.back() == ' ') out.pop_back();
    text = out;
  }
  if (text.empty()) return std::vector<int>{};
  std::string norm;
  if (add_dummy_prefix_) norm += escape_whitespaces_ ? std::string(kSpacePiece) : " ";
  for (char c : text) {
    if (c == ' ' && escape_whitespaces_) {
      norm += kSpacePiece;
    } else {
      norm += c;
    }
  }
  // Symbols: one per UTF-8 character, as a doubly linked list over `norm`.
  struct Sym {
    size_t begin, len;
    int prev, next;
  };
  std::vector<Sym> syms;
  for (size_t i = 0; i < norm.size();) {
    const size_t n = std::min(Utf8Len(static_cast<unsigned char>(norm[i])), norm.size() - i);
    syms.push_back({i, n, static_cast<int>(syms.size()) - 1, static_cast<int>(syms.size()) + 1});
    i += n;
  }
  syms.back().next = -1;
  struct Pair {
    float score;
    int left, right;
    size_t len;
  };
  auto cmp = [](const Pair& a, const Pair& b) {
    return a.score < b.score || (a.score == b.score && a.left > b.left);
  };
  std::priority_queue<Pair, std::vector<Pair>, decltype(cmp)> agenda(cmp);
  auto maybe_add = [&](int l, int r) {
    if (l < 0 || r < 0) return;
    const std::string piece = norm.substr(syms[l].begin, syms[l].len + syms[r].len);
    auto it = mergeable_.find(piece);
    if (it == mergeable_.end()) return;
    agenda.push({pieces_[it->second].score, l, r, piece.size()});
  };
  for (size_t i = 1; i < syms.size(); ++i) maybe_add(static_cast<int>(i) - 1, static_cast<int>(i));
  while (!agenda.empty()) {
    const Pair top = agenda.top();
    agenda.pop();
    Sym& l = syms[top.left];
    if (l.len == 0 || top.right < 0 || syms[top.right].len == 0 || l.next != top.right ||
        l.len + syms[top.right].len != top.len) {
      continue;  // stale pair
    }
    Sym& r = syms[top.right];
    l.len += r.len;
    r.len = 0;
    l.next = r.next;
    if (r.next >= 0) syms[r.next].prev = top.left;
    maybe_add(l.prev, top.left);
    maybe_add(top.left, l.next);
  }
  std::vector<int> ids;
  for (int i = 0; i >= 0 && i < static_cast<int>(syms.size()); i = syms[i].next) {
    const std::string piece = norm.substr(syms[i].begin, syms[i].len);
    auto it = mergeable_.find(piece);
    if (it != mergeable_.end()) {
      ids.push_back(it->second);
    } else if (byte_fallback_) {
      for (unsigned char c : piece) ids.push_back(byte_ids_[c]);
    } else {
      ids.push_back(unk_id_);
    }
  }
  return ids;
}

std::string Tokenizer::Decode(const std::vector<int>& ids) const {
  std::string out;
  for (int id : ids) {
    if (id < 0 || id >= vocab_size()) continue;
    const Piece& p = pieces_[id];
    if (p.type == PieceType::kByte) {
      out += static_cast<char>(std::stoi(p.text.substr(3, 2), nullptr, 16));
    } else if (p.type == PieceType::kNormal || p.type == PieceType::kUserDefined) {
      out += p.text;
    }
  }
  std::string decoded;
  for (size_t i = 0; i < out.size();) {
    if (out.compare(i, kSpacePiece.size(), kSpacePiece) == 0) {
      decoded += ' ';
      i += kSpacePiece.size();
    } else {
      decoded += out[i++];
    }
  }
  if (add_dummy_prefix_ && !decoded.empty() && decoded[0] == ' ') decoded.erase(0, 1);
  return decoded;
}

int Tokenizer::PieceToId(std::string_view piece) const {
  auto it = all_.find(std::string(piece));
  return it == all_.end() ? -1 : it->second;
}

std::string OpenVlaPromptText(std::string_view instruction) {
  return absl::StrCat("In: What action should the robot take to ",
                      PythonLowerBytes(TrimAsciiWhitespace(instruction)), "?\nOut:");
}

absl::StatusOr<std::vector<int>> Tokenizer::OpenVlaPromptIds(std::string_view instruction) const {
  if (TrimAsciiWhitespace(instruction).empty()) {
    return absl::InvalidArgumentError("instruction is empty");
  }
  if (const size_t bad = InvalidUtf8Offset(instruction); bad != std::string_view::npos) {
    return absl::InvalidArgumentError(
        absl::StrCat("instruction is not valid UTF-8 (byte ", bad, " of ", instruction.size(),
                     ": 0x", absl::Hex(static_cast<unsigned char>(instruction[bad]),
                                       absl::kZeroPad2), ")"));
  }
  ASSIGN_OR_RETURN(std::vector<int> text, Encode(OpenVlaPromptText(instruction)));
  if (space_piece_id_ < 0) {
    return absl::FailedPreconditionError("tokenizer has no \"\xE2\x96\x81\" piece for the prompt end");
  }
  std::vector<int> ids;
  ids.reserve(text.size() + 2);
  ids.push_back(bos_id_);
  ids.insert(ids.end(), text.begin(), text.end());
  if (ids.back() != space_piece_id_) ids.push_back(space_piece_id_);
  return ids;
}

}  // namespace vla::tokenizer
