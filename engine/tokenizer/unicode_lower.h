// Lower-casing of UTF-8 text exactly as Python 3's str.lower(): the OpenVLA reference lower-cases
// the instruction with `instruction.lower()` (openvla-spec.md §5), so the engine must produce the
// same text before tokenizing, for every script, not only ASCII.
//
// str.lower() is the full Unicode lowercase mapping of each code point (U+0130 "İ" becomes the two
// code points "i" U+0307), except that U+03A3 "Σ" becomes "ς" (U+03C2) in the Final_Sigma context
// (a cased letter before it, skipping case-ignorable characters, and none after it) and "σ"
// otherwise. The tables are generated from a CPython interpreter by gen_unicode_lower.py (see
// UnicodeLowerVersion() for which one); the Unicode version is the one that Python bundles.
#pragma once

#include <cstddef>
#include <string>
#include <string_view>

#include "absl/status/statusor.h"

namespace vla::tokenizer {

// The Python and Unicode versions the tables were measured on ("Python 3.11.7, Unicode 14.0.0").
const char* UnicodeLowerVersion();

// Offset of the first byte of `text` that is not part of well-formed UTF-8, or npos. Well-formed
// is what Python's strict bytes.decode("utf-8") accepts: no overlong forms, no surrogates
// (U+D800..U+DFFF), nothing above U+10FFFF, no truncated sequences.
size_t InvalidUtf8Offset(std::string_view text);

// `utf8`.lower() as Python 3 computes it. InvalidArgument when `utf8` is not well-formed UTF-8.
absl::StatusOr<std::string> PythonLower(std::string_view utf8);

// The same on any bytes: a byte that is not part of well-formed UTF-8 is kept as it is and counts
// as an uncased, non-case-ignorable character for the sigma rule. This equals Python's
// b.decode("utf-8", "surrogateescape").lower().encode("utf-8", "surrogateescape"); on valid UTF-8
// it equals PythonLower.
std::string PythonLowerBytes(std::string_view bytes);

// The context-free lowercase of one code point, as Python's chr(c).lower() (so U+03A3 gives
// U+03C3): writes one to three code points to `out` and returns how many. Code points outside
// the Unicode range or without a lowercase are returned unchanged.
int LowerCodePoint(char32_t c, char32_t out[3]);

// The character classes of the Final_Sigma rule, as CPython applies them: case-ignorable, and
// cased but not case-ignorable (a character that is both is skipped like an ignorable one).
bool IsCaseIgnorable(char32_t c);
bool IsCasedNotIgnorable(char32_t c);

}  // namespace vla::tokenizer
