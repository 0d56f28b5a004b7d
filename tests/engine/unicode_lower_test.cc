// vla::tokenizer::PythonLower against Python 3's str.lower(), through vectors measured on the
// interpreter by engine/tokenizer/gen_unicode_lower.py: the lowercase of every code point, the
// Final_Sigma outcome next to every code point, representative strings, and invalid UTF-8.
#include "engine/tokenizer/unicode_lower.h"

#include <algorithm>
#include <cstdint>
#include <iterator>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "gtest/gtest.h"

namespace vla::tokenizer {
namespace {
namespace vectors {
#include "engine/tokenizer/unicode_lower_test_vectors.inc"
}  // namespace vectors

constexpr char32_t kMaxCodePoint = 0x10FFFF;
constexpr char kCapitalSigma[] = "\xCE\xA3";  // U+03A3
constexpr char kSmallSigma[] = "\xCF\x83";    // U+03C3
constexpr char kFinalSigma[] = "\xCF\x82";    // U+03C2

std::string U(char32_t c) { return absl::StrFormat("U+%04X", static_cast<uint32_t>(c)); }

bool IsSurrogate(char32_t c) { return c >= 0xD800 && c <= 0xDFFF; }

std::string Utf8(char32_t c) {
  std::string s;
  if (c < 0x80) {
    s += static_cast<char>(c);
  } else if (c < 0x800) {
    s += static_cast<char>(0xC0 | (c >> 6));
    s += static_cast<char>(0x80 | (c & 0x3F));
  } else if (c < 0x10000) {
    s += static_cast<char>(0xE0 | (c >> 12));
    s += static_cast<char>(0x80 | ((c >> 6) & 0x3F));
    s += static_cast<char>(0x80 | (c & 0x3F));
  } else {
    s += static_cast<char>(0xF0 | (c >> 18));
    s += static_cast<char>(0x80 | ((c >> 12) & 0x3F));
    s += static_cast<char>(0x80 | ((c >> 6) & 0x3F));
    s += static_cast<char>(0x80 | (c & 0x3F));
  }
  return s;
}

std::string Hex(std::string_view s) {
  std::string out;
  for (unsigned char c : s) absl::StrAppendFormat(&out, "%02X ", c);
  return out;
}

// The lowercase of `c` that Python measured, as code points.
std::vector<char32_t> ExpectedLower(char32_t c) {
  const auto* single =
      std::lower_bound(std::begin(vectors::kChangedByLower), std::end(vectors::kChangedByLower), c,
                       [](const vectors::LowerVector& v, char32_t x) { return v.cp < x; });
  if (single != std::end(vectors::kChangedByLower) && single->cp == c) return {single->lower};
  for (const auto& m : vectors::kChangedByLowerMulti) {
    if (m.cp != c) continue;
    std::vector<char32_t> out;
    for (char32_t x : m.lower) {
      if (x != 0) out.push_back(x);
    }
    return out;
  }
  return {c};
}

TEST(UnicodeLowerTest, TablesAndVectorsComeFromTheSamePython) {
  EXPECT_EQ(
      std::string(UnicodeLowerVersion()),
      absl::StrCat("Python ", vectors::kPythonVersion, ", Unicode ", vectors::kUnicodeVersion));
  EXPECT_TRUE(std::is_sorted(std::begin(vectors::kChangedByLower),
                             std::end(vectors::kChangedByLower),
                             [](const auto& a, const auto& b) { return a.cp < b.cp; }));
}

TEST(UnicodeLowerTest, EveryCodePointLowersAsPython) {
  int changed = 0, mismatches = 0;
  for (char32_t c = 0; c <= kMaxCodePoint; ++c) {
    if (IsSurrogate(c)) continue;  // not encodable in UTF-8
    const std::vector<char32_t> expected = ExpectedLower(c);
    std::string expected_utf8;
    for (char32_t x : expected) expected_utf8 += Utf8(x);
    changed += expected_utf8 != Utf8(c);

    char32_t got[3];
    const int n = LowerCodePoint(c, got);
    const bool cp_ok = std::vector<char32_t>(got, got + n) == expected;
    const std::string text = Utf8(c);
    ASSERT_EQ(InvalidUtf8Offset(text), std::string_view::npos) << U(c);
    auto lowered = PythonLower(text);
    ASSERT_TRUE(lowered.ok()) << lowered.status();
    if ((!cp_ok || *lowered != expected_utf8) && ++mismatches <= 10) {
      ADD_FAILURE() << U(c) << ": got " << Hex(*lowered) << "want " << Hex(expected_utf8);
    }
  }
  EXPECT_EQ(mismatches, 0);
  EXPECT_EQ(changed, static_cast<int>(std::size(vectors::kChangedByLower) +
                                      std::size(vectors::kChangedByLowerMulti)));
}

// Next to every code point x, U+03A3 becomes final sigma exactly where Python's lower() made it
// final: after "A" x, after " " x, before x, before x "a".
TEST(UnicodeLowerTest, FinalSigmaContextMatchesPythonNextToEveryCodePoint) {
  const auto* run = std::begin(vectors::kSigmaOutcomes);
  int mismatches = 0;
  for (char32_t c = 0; c <= kMaxCodePoint; ++c) {
    while (std::next(run) != std::end(vectors::kSigmaOutcomes) && std::next(run)->first <= c) {
      ++run;
    }
    if (IsSurrogate(c)) continue;
    const std::string x = Utf8(c);
    const std::string patterns[4] = {"A" + x + kCapitalSigma, " " + x + kCapitalSigma,
                                     std::string("A") + kCapitalSigma + x,
                                     std::string("A") + kCapitalSigma + x + "a"};
    for (int k = 0; k < 4; ++k) {
      auto lowered = PythonLower(patterns[k]);
      ASSERT_TRUE(lowered.ok());
      // The sigma is last in patterns 0 and 1, right after "a" in 2 and 3.
      const std::string sigma =
          k < 2 ? lowered->substr(lowered->size() - 2) : lowered->substr(1, 2);
      ASSERT_TRUE(sigma == kSmallSigma || sigma == kFinalSigma) << U(c);
      const bool want_final = (run->bits >> k) & 1;
      if ((sigma == kFinalSigma) != want_final && ++mismatches <= 10) {
        ADD_FAILURE() << U(c) << ", pattern " << k << ": want " << (want_final ? "final" : "medial")
                      << " sigma";
      }
    }
    // The classes the rule is built on (see gen_unicode_lower.py).
    const bool after_cased = run->bits & 1, after_space = run->bits & 2;
    EXPECT_EQ(IsCaseIgnorable(c), after_cased && !after_space) << U(c);
    EXPECT_EQ(IsCasedNotIgnorable(c), after_space) << U(c);
  }
  EXPECT_EQ(mismatches, 0);
}

TEST(UnicodeLowerTest, StringsLowerAsPython) {
  for (const auto& v : vectors::kStrings) {
    auto lowered = PythonLower(v.text);
    ASSERT_TRUE(lowered.ok()) << lowered.status() << " for " << Hex(v.text);
    EXPECT_EQ(*lowered, v.lower) << "text: " << v.text;
    EXPECT_EQ(PythonLowerBytes(v.text), v.lower) << "text: " << v.text;
  }
}

TEST(UnicodeLowerTest, SpecialCases) {
  EXPECT_EQ(*PythonLower("PICK UP the Bowl"), "pick up the bowl");
  EXPECT_EQ(*PythonLower("CRÈME BRÛLÉE"), "crème brûlée");
  EXPECT_EQ(*PythonLower("İ"), "i\xCC\x87");  // U+0130 → "i" U+0307
  EXPECT_EQ(*PythonLower("ΟΔΥΣΣΕΥΣ"), "οδυσσευς");
  EXPECT_EQ(*PythonLower("Σ"), "σ");      // no cased letter before
  EXPECT_EQ(*PythonLower("ΑΣ'"), "ας'");  // the apostrophe is case-ignorable
  EXPECT_EQ(*PythonLower("ΑΣ'Α"), "ασ'α");
  // Titlecase DŽ, then the Ohm, Kelvin and Angstrom signs (U+2126, U+212A, U+212B).
  EXPECT_EQ(*PythonLower("ǅ \u2126 \u212A \u212B"), "ǆ ω k å");
  EXPECT_EQ(*PythonLower("\xF0\x90\x90\x80"), "\xF0\x90\x90\xA8");  // Deseret (4 bytes)
  EXPECT_EQ(*PythonLower(""), "");
}

TEST(UnicodeLowerTest, InvalidUtf8IsRejectedOrKeptByteForByte) {
  for (const auto& v : vectors::kInvalidUtf8) {
    EXPECT_NE(InvalidUtf8Offset(v.text), std::string_view::npos) << Hex(v.text);
    auto lowered = PythonLower(v.text);
    EXPECT_FALSE(lowered.ok()) << Hex(v.text);
    EXPECT_EQ(lowered.status().code(), absl::StatusCode::kInvalidArgument);
    // As Python's surrogateescape round trip.
    EXPECT_EQ(PythonLowerBytes(v.text), v.lower) << Hex(v.text);
  }
  EXPECT_EQ(InvalidUtf8Offset(std::string("ab\xFF") + "c"), 2u);
  EXPECT_EQ(InvalidUtf8Offset("\xC3\x89\xE2\x82"), 2u);
  EXPECT_EQ(InvalidUtf8Offset(std::string("a\0b", 3)), std::string_view::npos);
  // The edges of the well-formed ranges.
  for (const char* s : {"\x7F", "\xC2\x80", "\xDF\xBF", "\xE0\xA0\x80", "\xED\x9F\xBF",
                        "\xEE\x80\x80", "\xEF\xBF\xBF", "\xF0\x90\x80\x80", "\xF4\x8F\xBF\xBF"}) {
    EXPECT_EQ(InvalidUtf8Offset(s), std::string_view::npos) << Hex(s);
  }
  auto status = PythonLower("ok\xC0\xAF").status();
  EXPECT_NE(status.message().find("byte 2"), std::string::npos) << status;
}

}  // namespace
}  // namespace vla::tokenizer
