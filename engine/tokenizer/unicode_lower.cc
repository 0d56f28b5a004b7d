#include "engine/tokenizer/unicode_lower.h"

#include <algorithm>
#include <cstdint>
#include <iterator>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace vla::tokenizer {
namespace {

#include "engine/tokenizer/unicode_lower_table.inc"

constexpr char32_t kCapitalSigma = 0x3A3;
constexpr char32_t kSmallSigma = 0x3C3;
constexpr char32_t kFinalSigma = 0x3C2;
// A byte b that is not part of well-formed UTF-8 decodes to the lone surrogate U+DC00 + b (b >=
// 0x80), as Python's "surrogateescape" does; well-formed UTF-8 never yields a surrogate, and
// surrogates are neither cased nor case-ignorable and lower to themselves.
constexpr char32_t kEscapeBase = 0xDC00;

bool IsCont(unsigned char c) { return (c & 0xC0) == 0x80; }

// Decodes the code point at `s[i]` into `*cp` and returns its length in bytes, or 0 when `s[i]`
// does not start a well-formed sequence (Unicode Table 3-7, the strict UTF-8 of Python).
size_t DecodeOne(std::string_view s, size_t i, char32_t* cp) {
  const auto b = [&](size_t k) { return static_cast<unsigned char>(s[i + k]); };
  const size_t left = s.size() - i;
  const unsigned char c = b(0);
  if (c < 0x80) {
    *cp = c;
    return 1;
  }
  if (c >= 0xC2 && c <= 0xDF) {
    if (left < 2 || !IsCont(b(1))) return 0;
    *cp = (static_cast<char32_t>(c & 0x1F) << 6) | (b(1) & 0x3F);
    return 2;
  }
  if (c >= 0xE0 && c <= 0xEF) {
    if (left < 3 || !IsCont(b(1)) || !IsCont(b(2))) return 0;
    if (c == 0xE0 && b(1) < 0xA0) return 0;  // overlong
    if (c == 0xED && b(1) > 0x9F) return 0;  // surrogate
    *cp = (static_cast<char32_t>(c & 0x0F) << 12) | (static_cast<char32_t>(b(1) & 0x3F) << 6) |
          (b(2) & 0x3F);
    return 3;
  }
  if (c >= 0xF0 && c <= 0xF4) {
    if (left < 4 || !IsCont(b(1)) || !IsCont(b(2)) || !IsCont(b(3))) return 0;
    if (c == 0xF0 && b(1) < 0x90) return 0;  // overlong
    if (c == 0xF4 && b(1) > 0x8F) return 0;  // above U+10FFFF
    *cp = (static_cast<char32_t>(c & 0x07) << 18) | (static_cast<char32_t>(b(1) & 0x3F) << 12) |
          (static_cast<char32_t>(b(2) & 0x3F) << 6) | (b(3) & 0x3F);
    return 4;
  }
  return 0;  // continuation byte, C0/C1, F5..FF
}

// `s` as code points, each invalid byte escaped to a lone surrogate.
std::vector<char32_t> DecodeEscaped(std::string_view s) {
  std::vector<char32_t> cps;
  cps.reserve(s.size());
  for (size_t i = 0; i < s.size();) {
    char32_t cp;
    const size_t n = DecodeOne(s, i, &cp);
    if (n == 0) {
      cps.push_back(kEscapeBase + static_cast<unsigned char>(s[i]));
      i += 1;
    } else {
      cps.push_back(cp);
      i += n;
    }
  }
  return cps;
}

// Appends `cp` as UTF-8, or the original byte for an escaped one.
void AppendUtf8(char32_t cp, std::string* out) {
  if (cp < 0x80) {
    out->push_back(static_cast<char>(cp));
  } else if (cp >= kEscapeBase + 0x80 && cp <= kEscapeBase + 0xFF) {
    out->push_back(static_cast<char>(cp - kEscapeBase));
  } else if (cp < 0x800) {
    out->push_back(static_cast<char>(0xC0 | (cp >> 6)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  } else if (cp < 0x10000) {
    out->push_back(static_cast<char>(0xE0 | (cp >> 12)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 6) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  } else {
    out->push_back(static_cast<char>(0xF0 | (cp >> 18)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 12) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 6) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  }
}

template <size_t N>
bool InRanges(const CodeRange (&ranges)[N], char32_t c) {
  // The first range whose end is >= c.
  const CodeRange* r = std::lower_bound(std::begin(ranges), std::end(ranges), c,
                                        [](const CodeRange& r, char32_t v) { return r.hi < v; });
  return r != std::end(ranges) && r->lo <= c;
}

// CPython's handle_capital_sigma: U+03A3 at `i` is final when a cased character precedes it
// (skipping case-ignorable ones) and no cased character follows it (likewise).
bool IsFinalSigma(const std::vector<char32_t>& cps, size_t i) {
  size_t j = i;
  while (j > 0 && IsCaseIgnorable(cps[j - 1])) --j;
  if (j == 0 || !IsCasedNotIgnorable(cps[j - 1])) return false;
  j = i + 1;
  while (j < cps.size() && IsCaseIgnorable(cps[j])) ++j;
  return j == cps.size() || !IsCasedNotIgnorable(cps[j]);
}

std::string LowerDecoded(const std::vector<char32_t>& cps, size_t size_hint) {
  std::string out;
  out.reserve(size_hint + 8);
  char32_t low[3];
  for (size_t i = 0; i < cps.size(); ++i) {
    if (cps[i] == kCapitalSigma) {
      AppendUtf8(IsFinalSigma(cps, i) ? kFinalSigma : kSmallSigma, &out);
      continue;
    }
    const int n = LowerCodePoint(cps[i], low);
    for (int k = 0; k < n; ++k) AppendUtf8(low[k], &out);
  }
  return out;
}

}  // namespace

const char* UnicodeLowerVersion() {
  static const std::string* const kVersion =
      new std::string(absl::StrCat("Python ", kPythonVersion, ", Unicode ", kUnicodeVersion));
  return kVersion->c_str();
}

size_t InvalidUtf8Offset(std::string_view text) {
  char32_t cp;
  for (size_t i = 0; i < text.size();) {
    const size_t n = DecodeOne(text, i, &cp);
    if (n == 0) return i;
    i += n;
  }
  return std::string_view::npos;
}

int LowerCodePoint(char32_t c, char32_t out[3]) {
  if (c < 0x80) {
    out[0] = c >= 'A' && c <= 'Z' ? c + 32 : c;
    return 1;
  }
  if (c == kCapitalSigma) {
    out[0] = kSmallSigma;
    return 1;
  }
  for (const LowerMulti& m : kLowerMulti) {
    if (m.cp == c) {
      int n = 0;
      while (n < 3 && m.lower[n] != 0) {
        out[n] = m.lower[n];
        ++n;
      }
      return n;
    }
  }
  out[0] = c;
  // The last run that starts at or before c.
  const LowerRun* r = std::upper_bound(std::begin(kLowerRuns), std::end(kLowerRuns), c,
                                       [](char32_t v, const LowerRun& r) { return v < r.first; });
  if (r == std::begin(kLowerRuns)) return 1;
  --r;
  const char32_t offset = c - r->first;
  if (offset % r->stride == 0 && offset / r->stride < r->count) {
    out[0] = static_cast<char32_t>(static_cast<int64_t>(c) + r->delta);
  }
  return 1;
}

bool IsCaseIgnorable(char32_t c) { return InRanges(kCaseIgnorable, c); }

bool IsCasedNotIgnorable(char32_t c) { return InRanges(kCasedNotIgnorable, c); }

absl::StatusOr<std::string> PythonLower(std::string_view utf8) {
  if (const size_t bad = InvalidUtf8Offset(utf8); bad != std::string_view::npos) {
    return absl::InvalidArgumentError(
        absl::StrCat("invalid UTF-8 at byte ", bad, " (0x",
                     absl::Hex(static_cast<unsigned char>(utf8[bad]), absl::kZeroPad2), ")"));
  }
  return PythonLowerBytes(utf8);
}

std::string PythonLowerBytes(std::string_view bytes) {
  bool ascii = true;
  for (char c : bytes) ascii = ascii && static_cast<unsigned char>(c) < 0x80;
  if (ascii) {
    std::string out(bytes);
    for (char& c : out) {
      if (c >= 'A' && c <= 'Z') c = static_cast<char>(c + 32);
    }
    return out;
  }
  return LowerDecoded(DecodeEscaped(bytes), bytes.size());
}

}  // namespace vla::tokenizer
