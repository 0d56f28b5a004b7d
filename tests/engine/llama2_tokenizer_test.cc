// Conformance of the tokenizer path with the real Llama-2 vocabulary: a Hugging Face
// tokenizer.json converted by tools/lib/hf_tokenizer_json.h must give exactly the prompt
// ids of openvla-spec.md §5, the encodings of an independent JavaScript BPE, libsentencepiece's
// encodings, and the prompt ids of every golden case (made by transformers' LlamaTokenizerFast).
// The vocabulary is vendored in tests/data/llama2/ (PROVENANCE.md there); these tests never skip.
#include <cstdint>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "engine/checkpoint/safetensors.h"
#include "engine/tokenizer/tokenizer.h"
#include "tools/lib/hf_tokenizer_json.h"
#include "tools/lib/sentencepiece_reference.h"
#include "tools/lib/tiny_tokenizer.h"
#include "gtest/gtest.h"

namespace vla::tools {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using tokenizer::Tokenizer;

// Random valid UTF-8 strings (fixed seed) over pieces that stress a BPE encoder: words, runs of
// spaces, tabs, newlines, digits, punctuation, capitals, multi-byte and unseen characters.
std::vector<std::string> StressStrings(int n, uint64_t seed) {
  // clang-format off
  static const char* const kBits[] = {
      "the", "pick", "up", "bowl", "plate", "and", "put", "on", "in", "robot", "Out", "In",
      ":", "?", "!", ",", ".", "'", "\"", "(", ")", "-", " ", " ", " ", "  ", "   ", "\t", "\n",
      "0", "7", "42", "A", "Z", "é", "ü", "東", "京", "🦙", "Ω", "\xE2\x96\x81", "ab", "abc",
      "x", "q", "grabbed"};
  // clang-format on
  std::vector<std::string> out;
  uint64_t state = seed;
  auto next = [&state]() {
    uint64_t z = (state += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
  };
  for (int i = 0; i < n; ++i) {
    std::string s;
    const int parts = 1 + static_cast<int>(next() % 12);
    for (int k = 0; k < parts; ++k) s += kBits[next() % (sizeof(kBits) / sizeof(kBits[0]))];
    out.push_back(s);
  }
  return out;
}

std::string ReadBytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

// The vendored Llama-2 tokenizer (tests/data/llama2/convert.sh made it from llama-tokenizer-js).
const fs::path kLlama2Dir = fs::path(VLA_SOURCE_DIR) / "tests" / "data" / "llama2";

// The golden data directory: $VLA_GOLDEN_DATA (regenerated files) or the committed one.
fs::path GoldenDataDir() {
  const char* env = std::getenv("VLA_GOLDEN_DATA");
  return env != nullptr && *env != '\0' ? fs::path(env)
                                        : fs::path(VLA_SOURCE_DIR) / "tests" / "golden" / "data";
}

class Llama2TokenizerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    auto text = checkpoint::ReadGzipFile((kLlama2Dir / "tokenizer.json.gz").string());
    ASSERT_TRUE(text.ok()) << text.status();
    auto proto = SentencePieceModelFromHfTokenizerJson(*text, &report_);
    ASSERT_TRUE(proto.ok()) << proto.status();
    auto t = Tokenizer::FromSerializedProto(*proto);
    ASSERT_TRUE(t.ok()) << t.status();
    tok_ = t->release();
    proto_ = new std::string(*std::move(proto));
  }
  static void TearDownTestSuite() {
    delete tok_;
    delete proto_;
    tok_ = nullptr;
    proto_ = nullptr;
  }
  static HfConversionReport report_;
  static Tokenizer* tok_;
  static std::string* proto_;  // the converted tokenizer.model
};
HfConversionReport Llama2TokenizerTest::report_;
Tokenizer* Llama2TokenizerTest::tok_ = nullptr;
std::string* Llama2TokenizerTest::proto_ = nullptr;

// openvla-spec.md §5: the instruction is the text between "take to " and "?".
std::string InstructionOf(const std::string& prompt) {
  const std::string lead = "take to ";
  const size_t b = prompt.find(lead) + lead.size();
  return prompt.substr(b, prompt.rfind('?') - b);
}

TEST_F(Llama2TokenizerTest, ConvertsTheWholeVocabulary) {
  ASSERT_NE(tok_, nullptr);
  EXPECT_EQ(report_.pieces, 32000);
  EXPECT_EQ(report_.unreachable_pieces, 0);
  EXPECT_EQ(tok_->vocab_size(), 32000);
  EXPECT_EQ(tok_->bos_id(), 1);
  EXPECT_EQ(tok_->PieceToId("\xE2\x96\x81"), 29871);
  EXPECT_EQ(tok_->PieceToId("<0x0A>"), 13);
}

TEST_F(Llama2TokenizerTest, SpecVectorPickUpTheBlackBowl) {
  ASSERT_NE(tok_, nullptr);
  const std::string prompt =
      "In: What action should the robot take to pick up the black bowl between the plate and the "
      "ramekin and place it on the plate?\nOut: ";
  const std::vector<int> expected = {1,     512,  29901, 1724,  3158, 881,   278,   19964, 2125,
                                     304,   5839, 701,   278,   4628, 12580, 29880, 1546,  278,
                                     15284, 322,  278,   364,   420,  9089,  322,   2058,  372,
                                     373,   278,  15284, 29973, 13,   3744,  29901, 29871};
  auto ids = tok_->OpenVlaPromptIds(InstructionOf(prompt));
  ASSERT_TRUE(ids.ok()) << ids.status();
  EXPECT_EQ(*ids, expected);
  EXPECT_EQ(ids->size() + 256, 291u);  // LLM prefill length
  // The prompt as given (trailing space) tokenizes to the same ids after BOS.
  auto direct = tok_->Encode(prompt);
  ASSERT_TRUE(direct.ok());
  EXPECT_EQ(*direct, std::vector<int>(expected.begin() + 1, expected.end()));
}

TEST_F(Llama2TokenizerTest, SpecVectorAlphabetSoup) {
  ASSERT_NE(tok_, nullptr);
  const std::vector<int> expected = {1,    512,  29901, 1724,  3158,  881, 278,  19964, 2125, 304,
                                     1925, 1716, 278,   22968, 22300, 322, 278,  6454,  1219, 12507,
                                     346,  297,  278,   25972, 29973, 13,  3744, 29901, 29871};
  auto ids =
      tok_->OpenVlaPromptIds("put both the alphabet soup and the tomato sauce in the basket");
  ASSERT_TRUE(ids.ok()) << ids.status();
  EXPECT_EQ(*ids, expected);
}

TEST_F(Llama2TokenizerTest, MatchesTheReferenceEncodings) {
  ASSERT_NE(tok_, nullptr);
  const json refs = json::parse(ReadBytes(kLlama2Dir / "reference_encodings.json"));
  ASSERT_GT(refs.size(), 10u);
  for (const json& r : refs) {
    const std::string text = r["text"];
    auto ids = tok_->Encode(text);
    ASSERT_TRUE(ids.ok());
    EXPECT_EQ(*ids, r["ids"].get<std::vector<int>>()) << "text: \"" << text << "\"";
    EXPECT_EQ(tok_->Decode(*ids), text);
  }
}

// The golden cases feed the reference's prompt ids (transformers' LlamaTokenizerFast on the
// vendored tokenizer.json, after Python's str.lower of the instruction) to the engine; the
// engine's own prompt path must produce exactly those ids from the instruction text.
TEST_F(Llama2TokenizerTest, GoldenCasePromptIdsMatchTheEnginesPromptPath) {
  ASSERT_NE(tok_, nullptr);
  const fs::path cases = GoldenDataDir() / "v2" / "cases.json";
  ASSERT_TRUE(fs::exists(cases)) << cases;
  const json j = json::parse(ReadBytes(cases));
  ASSERT_GE(j["cases"].size(), 5u);
  for (const json& c : j["cases"]) {
    const std::string instruction = c["instruction"];
    auto ids = tok_->OpenVlaPromptIds(instruction);
    ASSERT_TRUE(ids.ok()) << ids.status();
    EXPECT_EQ(*ids, c["input_ids"].get<std::vector<int>>()) << "instruction: " << instruction;
    EXPECT_EQ(tokenizer::OpenVlaPromptText(instruction), c["prompt"].get<std::string>());
  }
}

// The converted model encodes and decodes in the engine's tokenizer exactly as in
// libsentencepiece (the HF equivalence itself is checked above).
TEST_F(Llama2TokenizerTest, EngineTokenizerMatchesLibSentencePiece) {
  ASSERT_NE(tok_, nullptr);
  auto ref = SentencePieceReference::FromSerializedProto(*proto_);
  ASSERT_TRUE(ref.ok()) << ref.status();
  std::vector<std::string> texts = StressStrings(3000, 5);
  const std::vector<std::string> corpus = TinyTokenizerCorpus();
  for (size_t i = 0; i < corpus.size(); i += 7) texts.push_back(corpus[i]);
  int mismatches = 0;
  for (const std::string& text : texts) {
    auto ours = tok_->Encode(text);
    auto theirs = (*ref)->Encode(text);
    ASSERT_TRUE(ours.ok());
    ASSERT_TRUE(theirs.ok());
    if (*ours != *theirs && ++mismatches <= 5)
      ADD_FAILURE() << "encode differs: \"" << text << "\"";
    auto decoded = (*ref)->Decode(*theirs);
    ASSERT_TRUE(decoded.ok());
    if (tok_->Decode(*theirs) != *decoded && ++mismatches <= 5) {
      ADD_FAILURE() << "decode differs: \"" << text << "\"";
    }
  }
  EXPECT_EQ(mismatches, 0) << "of " << texts.size() << " strings";
}

// --- Converter on synthetic tokenizer.json files ----------------------------------------------

json MiniTokenizerJson() {
  // Ids chosen so that scoring by id would merge "ab" first; the merge ranks say "bc" first.
  const std::string sp = "\xE2\x96\x81";  // "▁"
  const std::vector<std::string> vocab = {"<unk>", "<s>", "</s>",   sp,   "a",  "b",
                                          "c",     "ab",  sp + "a", "bc", "abc"};
  json v = json::object();
  for (size_t i = 0; i < vocab.size(); ++i) v[vocab[i]] = i;
  const auto special = [](int id, const char* c) {
    return json{{"id", id}, {"content", c}, {"special", true}};
  };
  return {
      {"added_tokens",
       {special(0, "<unk>"), special(1, "<s>"), special(2, "</s>"), special(32000, "<PAD>")}},
      {"normalizer",
       {{"type", "Sequence"},
        {"normalizers",
         {{{"type", "Prepend"}, {"prepend", "\xE2\x96\x81"}},
          {{"type", "Replace"}, {"pattern", {{"String", " "}}}, {"content", "\xE2\x96\x81"}}}}}},
      {"pre_tokenizer", nullptr},
      {"model",
       {{"type", "BPE"},
        {"unk_token", "<unk>"},
        {"byte_fallback", false},
        {"vocab", v},
        {"merges", {"b c", "a b", "\xE2\x96\x81 a", json::array({"a", "bc"})}}}},
  };
}

TEST(HfTokenizerJsonTest, ScoresFollowMergeRanks) {
  HfConversionReport report;
  auto proto = SentencePieceModelFromHfTokenizerJson(MiniTokenizerJson().dump(), &report);
  ASSERT_TRUE(proto.ok()) << proto.status();
  EXPECT_EQ(report.pieces, 11);
  EXPECT_EQ(report.merges, 4);
  EXPECT_EQ(report.merged_pieces, 4);
  EXPECT_EQ(report.non_contiguous_pieces, 0);
  EXPECT_EQ(report.skipped_added_tokens, 1);  // <PAD> (id 32000) is outside the vocabulary
  auto tok = Tokenizer::FromSerializedProto(*proto);
  ASSERT_TRUE(tok.ok()) << tok.status();
  EXPECT_EQ((*tok)->vocab_size(), 11);
  EXPECT_EQ((*tok)->bos_id(), 1);
  // Hugging Face: "▁abc" → (b,c) rank 0 → (▁,a) rank 2 → [▁a, bc]; "abc" needs (a,bc) which
  // no longer exists. Scoring by id would give [▁, abc].
  auto ids = (*tok)->Encode("abc");
  ASSERT_TRUE(ids.ok());
  EXPECT_EQ(*ids, (std::vector<int>{8, 9}));
  auto ids2 = (*tok)->Encode("ab ca");
  ASSERT_TRUE(ids2.ok());
  EXPECT_EQ(*ids2, (std::vector<int>{3, 7, 3, 6, 4}));  // ▁ ab ▁ c a: (a,b) outranks (▁,a)
}

TEST(HfTokenizerJsonTest, AcceptsTheMetaspaceSpelling) {
  json j = MiniTokenizerJson();
  j["normalizer"] = nullptr;
  j["pre_tokenizer"] = {{"type", "Metaspace"},
                        {"replacement", "\xE2\x96\x81"},
                        {"prepend_scheme", "first"},
                        {"split", false}};
  auto proto = SentencePieceModelFromHfTokenizerJson(j.dump());
  ASSERT_TRUE(proto.ok()) << proto.status();
  auto tok = Tokenizer::FromSerializedProto(*proto);
  ASSERT_TRUE(tok.ok());
  EXPECT_EQ(*(*tok)->Encode("abc"), (std::vector<int>{8, 9}));
}

TEST(HfTokenizerJsonTest, RejectsWhatItCannotConvertExactly) {
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson("{").ok());
  json wordpiece = MiniTokenizerJson();
  wordpiece["model"]["type"] = "WordPiece";
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson(wordpiece.dump()).ok());
  json splitting = MiniTokenizerJson();
  splitting["normalizer"] = nullptr;
  splitting["pre_tokenizer"] = {{"type", "Metaspace"},
                                {"replacement", "\xE2\x96\x81"},
                                {"prepend_scheme", "always"},
                                {"split", true}};
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson(splitting.dump()).ok());
  json bad_merge = MiniTokenizerJson();
  bad_merge["model"]["merges"].push_back("c a");  // "ca" is not a piece
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson(bad_merge.dump()).ok());
  json sparse = MiniTokenizerJson();
  sparse["model"]["vocab"]["abc"] = 99;
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson(sparse.dump()).ok());
  json no_unk = MiniTokenizerJson();
  no_unk["model"]["unk_token"] = "<nope>";
  EXPECT_FALSE(SentencePieceModelFromHfTokenizerJson(no_unk.dump()).ok());
}

}  // namespace
}  // namespace vla::tools
