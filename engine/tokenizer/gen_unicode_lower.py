#!/usr/bin/env python3
"""Generates the tables behind vla::tokenizer::PythonLower (engine/tokenizer/unicode_lower.h).

PythonLower lower-cases UTF-8 text exactly as Python 3's str.lower() does, because the OpenVLA
reference lower-cases the instruction with `instruction.lower()` (openvla-spec.md §5). CPython's
str.lower() is
  * the full lowercase mapping of each code point (UnicodeData.txt plus the unconditional
    SpecialCasing.txt entries; U+0130 is the only multi-code-point one: "i" + U+0307), except
  * U+03A3 (capital sigma), which becomes U+03C2 (final sigma) in the Final_Sigma context
        \\p{cased} \\p{case-ignorable}* U+03A3 !( \\p{case-ignorable}* \\p{cased} )
    and U+03C3 otherwise (CPython's handle_capital_sigma, Objects/unicodeobject.c). Scanning stops
    at the first character that is not case-ignorable, so a character that is both cased and
    case-ignorable (U+0345, modifier letters) counts as ignorable only.

Everything is measured on this interpreter, with the standard library only:
  * the mapping from chr(c).lower() for every code point,
  * the two character classes of the sigma rule from str.lower() itself, since unicodedata does
    not expose Cased / Case_Ignorable: for a character x,
        ("A" + x + "Σ").lower() ends in "ς"  <=>  x is case-ignorable or cased,
        (" " + x + "Σ").lower() ends in "ς"  <=>  x is cased and not case-ignorable.
The tables are then re-checked against str.lower() through a Python model of the C++ lookup on
every code point and on random strings dense in sigmas, cased and case-ignorable characters.

Outputs (both committed; rerun after changing Python, and record the version):
  engine/tokenizer/unicode_lower_table.inc         the compact tables (included by unicode_lower.cc)
  engine/tokenizer/unicode_lower_test_vectors.inc  vectors measured with str.lower() for
                                                   tests/engine/unicode_lower_test.cc

Usage:  python3 engine/tokenizer/gen_unicode_lower.py          (writes both files)
        python3 engine/tokenizer/gen_unicode_lower.py --check  (fails if they are out of date)
"""

from __future__ import annotations

import argparse
import bisect
import os
import platform
import random
import sys
import unicodedata

HERE = os.path.dirname(os.path.abspath(__file__))
TABLE_PATH = os.path.join(HERE, "unicode_lower_table.inc")
VECTORS_PATH = os.path.join(HERE, "unicode_lower_test_vectors.inc")

MAX_CP = 0x110000
CAP_SIGMA, SMALL_SIGMA, FINAL_SIGMA = "\u03a3", "\u03c3", "\u03c2"


def is_scalar(c: int) -> bool:
    return not 0xD800 <= c <= 0xDFFF


# ---------------------------------------------------------------------------------------------
# Measurements on str.lower().


def measure_mapping() -> dict[int, str]:
    """Code point -> chr(c).lower() for every code point that lower() changes."""
    out = {}
    for c in range(MAX_CP):
        low = chr(c).lower()
        if low != chr(c):
            out[c] = low
    return out


def sigma_outcomes(x: str) -> tuple[bool, bool, bool, bool]:
    """Whether Σ becomes ς in "A x Σ", " x Σ", "A Σ x", "A Σ x a" (no spaces in the strings)."""
    return (
        ("A" + x + CAP_SIGMA).lower()[-1] == FINAL_SIGMA,
        (" " + x + CAP_SIGMA).lower()[-1] == FINAL_SIGMA,
        ("A" + CAP_SIGMA + x).lower()[1] == FINAL_SIGMA,
        ("A" + CAP_SIGMA + x + "a").lower()[1] == FINAL_SIGMA,
    )


def measure_classes() -> tuple[list[int], list[int]]:
    """The code points that are case-ignorable, and those cased but not case-ignorable."""
    ignorable, cased = [], []
    for c in range(MAX_CP):
        before_cased, before_space, _, _ = sigma_outcomes(chr(c))
        if before_cased and not before_space:
            ignorable.append(c)
        if before_space:
            cased.append(c)
    return ignorable, cased


# ---------------------------------------------------------------------------------------------
# Compression.


def make_runs(mapping: dict[int, str]) -> list[tuple[int, int, int, int]]:
    """(first, count, stride, delta) runs covering the single-code-point mappings: the code
    points first + k * stride (k < count) lower to themselves + delta. Greedy over the sorted
    changed code points; the spans of the runs are disjoint and increasing."""
    cps = sorted(c for c, low in mapping.items() if len(low) == 1 and c != ord(CAP_SIGMA))
    runs = []
    i = 0
    while i < len(cps):
        first = cps[i]
        delta = ord(mapping[first]) - first
        best_n, best_stride = 1, 1
        for stride in (1, 2):
            n = 1
            while (i + n < len(cps) and cps[i + n] == first + n * stride
                   and ord(mapping[cps[i + n]]) - cps[i + n] == delta):
                n += 1
            if n > best_n:
                best_n, best_stride = n, stride
        runs.append((first, best_n, best_stride, delta))
        i += best_n
    return runs


def make_ranges(cps: list[int]) -> list[tuple[int, int]]:
    ranges: list[list[int]] = []
    for c in cps:
        if ranges and ranges[-1][1] == c - 1:
            ranges[-1][1] = c
        else:
            ranges.append([c, c])
    return [(lo, hi) for lo, hi in ranges]


# ---------------------------------------------------------------------------------------------
# A Python model of the C++ lookup (unicode_lower.cc), checked against str.lower().


class Model:
    def __init__(self, runs, multi, ignorable, cased):
        self.runs = runs
        self.run_firsts = [r[0] for r in runs]
        self.multi = dict(multi)
        self.ignorable = ignorable
        self.ign_los = [r[0] for r in ignorable]
        self.cased = cased
        self.cased_los = [r[0] for r in cased]

    @staticmethod
    def _in(ranges, los, c):
        i = bisect.bisect_right(los, c) - 1
        return i >= 0 and c <= ranges[i][1]

    def is_ignorable(self, c):
        return self._in(self.ignorable, self.ign_los, c)

    def is_cased(self, c):
        return self._in(self.cased, self.cased_los, c)

    def lower_cp(self, c):
        if c in self.multi:
            return self.multi[c]
        i = bisect.bisect_right(self.run_firsts, c) - 1
        if i >= 0:
            first, count, stride, delta = self.runs[i]
            if c <= first + (count - 1) * stride and (c - first) % stride == 0:
                return chr(c + delta)
        return chr(c)

    def lower(self, s):
        cps = [ord(ch) for ch in s]
        out = []
        for i, c in enumerate(cps):
            if c != ord(CAP_SIGMA):
                out.append(self.lower_cp(c))
                continue
            j = i - 1
            while j >= 0 and self.is_ignorable(cps[j]):
                j -= 1
            final = j >= 0 and self.is_cased(cps[j])
            if final:
                j = i + 1
                while j < len(cps) and self.is_ignorable(cps[j]):
                    j += 1
                final = j == len(cps) or not self.is_cased(cps[j])
            out.append(FINAL_SIGMA if final else SMALL_SIGMA)
        return "".join(out)


def check_model(model: Model, mapping, ignorable_cps, cased_cps) -> int:
    for c in range(MAX_CP):
        if model.lower(chr(c)) != chr(c).lower():
            sys.exit(f"model differs from str.lower() on U+{c:04X}")
    rng = random.Random(20240601)
    pool = [chr(c) for c in rng.sample(ignorable_cps, 200) + rng.sample(cased_cps, 200)]
    pool += [CAP_SIGMA] * 60 + list(" .'a1\u0130\u0345") + [chr(c) for c in rng.sample(
        sorted(mapping), 100)] + [chr(rng.randrange(MAX_CP)) for _ in range(100)]
    n = 0
    for _ in range(200000):
        s = "".join(rng.choice(pool) for _ in range(rng.randrange(1, 9)))
        if model.lower(s) != s.lower():
            sys.exit(f"model differs from str.lower() on {s!r}")
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# C++ output.


def cpp_literal(b: bytes) -> str:
    """A C++ string literal of the bytes: printable ASCII as is, the rest as 3-digit octal."""
    out = []
    for x in b:
        ch = chr(x)
        if 0x20 <= x < 0x7F and ch not in '"\\?':
            out.append(ch)
        else:
            out.append(f"\\{x:03o}")
    return '"' + "".join(out) + '"'


def wrap(items: list[str], indent: int = 4, width: int = 100) -> list[str]:
    lines, cur = [], " " * indent
    for it in items:
        piece = it + ","
        if len(cur) + len(piece) + 1 > width and cur.strip():
            lines.append(cur.rstrip())
            cur = " " * indent
        cur += piece + " "
    if cur.strip():
        lines.append(cur.rstrip())
    return lines


def header(what: str) -> list[str]:
    return [
        f"// {what}",
        "// GENERATED by engine/tokenizer/gen_unicode_lower.py; do not edit. Measured on Python "
        f"{platform.python_version()}",
        f"// (unicodedata.unidata_version {unicodedata.unidata_version}).",
        "// clang-format off",
        "",
        f'inline constexpr char kPythonVersion[] = "{platform.python_version()}";',
        f'inline constexpr char kUnicodeVersion[] = "{unicodedata.unidata_version}";',
        "",
    ]


def table_text(runs, multi, ignorable, cased) -> str:
    lines = header("Python 3 str.lower() tables for unicode_lower.cc (inside its namespace).")
    lines += [
        "// {first, count, stride, delta}: first + k * stride (k < count) lowers to itself +",
        "// delta. Sorted; the spans are disjoint. U+03A3 (context-dependent) and kLowerMulti are",
        "// not here.",
        "struct LowerRun {",
        "  char32_t first;",
        "  uint16_t count;",
        "  uint16_t stride;",
        "  int32_t delta;",
        "};",
        f"inline constexpr LowerRun kLowerRuns[{len(runs)}] = {{",
    ]
    lines += wrap([f"{{0x{f:05X}, {n}, {s}, {d}}}" for f, n, s, d in runs])
    lines += ["};", "", "// Code points whose lowercase is more than one code point (0-padded).",
              "struct LowerMulti {", "  char32_t cp;", "  char32_t lower[3];", "};",
              f"inline constexpr LowerMulti kLowerMulti[{len(multi)}] = {{"]
    lines += wrap(["{0x%05X, {%s}}" % (c, ", ".join("0x%05X" % ord(ch) for ch in
                                                      (low + "\0\0\0")[:3]))
                   for c, low in multi])
    lines += ["};", "", "// Inclusive code point ranges, sorted and disjoint.",
              "struct CodeRange {", "  char32_t lo;", "  char32_t hi;", "};",
              "// Case_Ignorable as CPython's str.lower() sees it (measured).",
              f"inline constexpr CodeRange kCaseIgnorable[{len(ignorable)}] = {{"]
    lines += wrap([f"{{0x{lo:05X}, 0x{hi:05X}}}" for lo, hi in ignorable])
    lines += ["};", "// Cased and not Case_Ignorable (the only cased characters the sigma rule "
              "can see).", f"inline constexpr CodeRange kCasedNotIgnorable[{len(cased)}] = {{"]
    lines += wrap([f"{{0x{lo:05X}, 0x{hi:05X}}}" for lo, hi in cased])
    lines += ["};", "", "// clang-format on", ""]
    return "\n".join(lines)


def sigma_outcome_runs() -> list[tuple[int, int]]:
    """(first code point, outcome bits) wherever the 4-bit sigma_outcomes() value changes, over
    all code points (surrogates included: Python can hold them; the C++ test skips them)."""
    runs = []
    prev = None
    for c in range(MAX_CP):
        bits = sum(int(b) << k for k, b in enumerate(sigma_outcomes(chr(c))))
        if bits != prev:
            runs.append((c, bits))
            prev = bits
    return runs


def sample_strings(mapping, ignorable_cps, cased_cps) -> list[str]:
    """Representative strings for the C++ string test: instructions, Greek words, the special
    cases, then random mixes dense in sigmas."""
    fixed = [
        "", "a", "A", "Put the CRÈME BRÛLÉE on the ΠΙΆΤΟ",
        "PICK UP THE BLACK BOWL", "Zürich ÉCOLE ÜBER Ωmega ДОМ", "ΟΔΥΣΣΕΥΣ", "ΣΊΣΥΦΟΣ.",
        "Σ", "ΑΣ", "ΣΑ", "Α Σ Β", "ΑΣ ΒΣ", "ΑΣ'", "ΑΣ'Α", "Α'Σ", "ΑΣ\u00ad", "ΑΣ\u00adΒ",
        "ΑΣ\u0301", "Α\u0301Σ", "ΑΣ\u0345", "\u0345Σ", "Α\u02b0Σ", "ΑΣ\u02b0Α", "ΑΣ1", "1Σ",
        "ΑΣΣ", "ΑΣΣΑ", "ΑΣ.Σ", "İSTANBUL", "İΣ", "Iİı", "ǅǄǆ ǈǇ", "ẞ straße", "K Å Ω",
        "ⅫⅠ ⒶⓏ", "ＡＢＣ ＡΣ", "𐐀𐐁 𐐨", "ᲐᲑᲒ", "ᏸᏹ Ᏸ", "🦙 LLAMA 東京", "tab\tNEW\nLINE",
        "ΘΕΣ ΤΟ ΠΙΆΤΟ ΣΤΟ ΤΡΑΠΈΖΙ", "ПОЛОЖИ ЯБЛОКО В МИСКУ", "ΣΑΣ ΣΑΣ'",
    ]
    rng = random.Random(7)
    pool = ([CAP_SIGMA] * 30 + [chr(c) for c in rng.sample(ignorable_cps, 40)]
            + [chr(c) for c in rng.sample(cased_cps, 40)]
            + [chr(c) for c in rng.sample(sorted(mapping), 40)]
            + list(" .'aZ\u0130"))
    pool = [ch for ch in pool if is_scalar(ord(ch))]
    out = list(fixed)
    while len(out) < 250:
        out.append("".join(rng.choice(pool) for _ in range(rng.randrange(1, 7))))
    return out


def invalid_utf8_samples() -> list[bytes]:
    return [
        b"\x80", b"\xbf", b"\xc0\xaf", b"\xc1\xbf", b"\xc2", b"\xc2A", b"\xe0\x80\xaf",
        b"\xe0\x9f\xbf", b"\xed\xa0\x80", b"\xed\xbf\xbf", b"\xe2\x82", b"\xe2\x82A",
        b"\xf0\x8f\xbf\xbf", b"\xf4\x90\x80\x80", b"\xf5\x80\x80\x80", b"\xff", b"\xfe",
        b"\xf0\x9f\xa6", b"A\xce\xa3\xff", b"\xce\xa3\xff\xce\xa3", b"\xce\xb1\xce\xa3\x80",
        b"\xce\xb1\xce\xa3\x80\xce\xb1", b"CR\xc3\x88ME\xc3", b"\xc3\x88\xed\xa0\x80\xc3\x89",
    ]


def literal_lines(b: bytes, indent: str, width: int = 100) -> list[str]:
    """cpp_literal(b) split into adjacent literals so that each line fits `width` (with the
    indent and a trailing "," or "},")."""
    pieces = [cpp_literal(bytes([x]))[1:-1] for x in b]
    lines, cur = [], ""
    for p in pieces:
        if len(indent) + len(cur) + len(p) + 4 > width:
            lines.append(indent + '"' + cur + '"')
            cur = ""
        cur += p
    lines.append(indent + '"' + cur + '"')
    return lines


def string_vector_lines(text: bytes, low: bytes) -> list[str]:
    one = f"    {{{cpp_literal(text)}, {cpp_literal(low)}}},"
    if len(one) <= 100:
        return [one]
    a, b = literal_lines(text, "     "), literal_lines(low, "     ")
    a[0] = "    {" + a[0].lstrip()
    a[-1] += ","
    b[-1] += "},"
    return a + b


def vectors_text(mapping, outcome_runs, strings, invalid) -> str:
    lines = header("Test vectors measured with Python's str.lower() for "
                   "tests/engine/unicode_lower_test.cc.")
    single = sorted(c for c, low in mapping.items() if len(low) == 1)
    multi = sorted(c for c, low in mapping.items() if len(low) > 1)
    lines += [
        "// Every code point whose chr(c).lower() differs from it, with that lowercase: one code",
        "// point in kChangedByLower, several in kChangedByLowerMulti (0-padded). Every other code",
        "// point lowers to itself.",
        "struct LowerVector {",
        "  char32_t cp;",
        "  char32_t lower;",
        "};",
        f"inline constexpr LowerVector kChangedByLower[{len(single)}] = {{",
    ]
    lines += wrap(["{0x%X, 0x%X}" % (c, ord(mapping[c])) for c in single])
    lines += ["};", "struct LowerMultiVector {", "  char32_t cp;", "  char32_t lower[3];", "};",
              f"inline constexpr LowerMultiVector kChangedByLowerMulti[{len(multi)}] = {{"]
    lines += wrap(["{0x%X, {%s}}" % (c, ", ".join(
        "0x%X" % x for x in ([ord(ch) for ch in mapping[c]] + [0, 0, 0])[:3])) for c in multi])
    lines += [
        "};",
        "",
        "// For a character x, bit k tells whether S = U+03A3 lowered to U+03C2 in pattern k:",
        '// 0: "A" x S, 1: " " x S, 2: "A" S x, 3: "A" S x "a". The value holds from `first`',
        "// up to the next entry's first (the last entry up to U+10FFFF).",
        "struct SigmaOutcomeRun {",
        "  char32_t first;",
        "  uint8_t bits;",
        "};",
        f"inline constexpr SigmaOutcomeRun kSigmaOutcomes[{len(outcome_runs)}] = {{",
    ]
    lines += wrap([f"{{0x{c:X}, {b}}}" for c, b in outcome_runs])
    lines += ["};", "", "// {text, text.lower()} as UTF-8.", "struct StringVector {",
              "  const char* text;", "  const char* lower;", "};",
              f"inline constexpr StringVector kStrings[{len(strings)}] = {{"]
    for s in strings:
        lines += string_vector_lines(s.encode(), s.lower().encode())
    lines += [
        "};",
        "",
        "// Invalid UTF-8, and what Python's lower() does to it through surrogateescape:",
        "// b.decode('utf-8', 'surrogateescape').lower().encode('utf-8', 'surrogateescape').",
        f"inline constexpr StringVector kInvalidUtf8[{len(invalid)}] = {{",
    ]
    for b in invalid:
        try:
            b.decode("utf-8")
            sys.exit(f"{b!r} is valid UTF-8")
        except UnicodeDecodeError:
            pass
        low = b.decode("utf-8", "surrogateescape").lower().encode("utf-8", "surrogateescape")
        lines += string_vector_lines(b, low)
    lines += ["};", "", "// clang-format on", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="compare with the committed files instead of writing them")
    args = ap.parse_args()

    mapping = measure_mapping()
    multi = sorted((c, low) for c, low in mapping.items() if len(low) > 1)
    if any(len(low) > 3 for _, low in multi):
        sys.exit("a lowercase mapping longer than 3 code points")
    if mapping[ord(CAP_SIGMA)] != SMALL_SIGMA:
        sys.exit("unexpected lower() of U+03A3 in isolation")
    runs = make_runs(mapping)
    if max(n for _, n, _, _ in runs) > 0xFFFF:
        sys.exit("run too long for uint16_t")
    ignorable_cps, cased_cps = measure_classes()
    ignorable, cased = make_ranges(ignorable_cps), make_ranges(cased_cps)
    model = Model(runs, multi, ignorable, cased)
    n_random = check_model(model, mapping, ignorable_cps, cased_cps)

    outputs = {
        TABLE_PATH: table_text(runs, multi, ignorable, cased),
        VECTORS_PATH: vectors_text(mapping, sigma_outcome_runs(),
                                   sample_strings(mapping, ignorable_cps, cased_cps),
                                   invalid_utf8_samples()),
    }
    print(f"Python {platform.python_version()}, Unicode {unicodedata.unidata_version}: "
          f"{len(mapping)} code points change ({len(multi)} to several), {len(runs)} runs, "
          f"{len(ignorable)} case-ignorable and {len(cased)} cased ranges; the model matches "
          f"str.lower() on all code points and {n_random} random strings.")
    stale = []
    for path, text in outputs.items():
        if args.check:
            try:
                with open(path, encoding="ascii") as f:
                    if f.read() != text:
                        stale.append(path)
            except FileNotFoundError:
                stale.append(path)
        else:
            with open(path, "w", encoding="ascii", newline="\n") as f:
                f.write(text)
            print(f"wrote {os.path.relpath(path)} ({len(text)} bytes)")
    if stale:
        sys.exit("out of date (rerun without --check): " + ", ".join(stale))


if __name__ == "__main__":
    main()
