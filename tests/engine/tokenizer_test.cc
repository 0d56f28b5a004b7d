// vla::tokenizer::Tokenizer and the OpenVLA prompt builder on the tiny model's tokenizer
// (tools/lib/tiny_tokenizer.h), which has Llama-2's shape: BOS 1, byte fallback, a "▁"
// piece, the action bins as the last 256 pieces.
#include "engine/tokenizer/tokenizer.h"

#include <algorithm>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "tools/lib/sentencepiece_reference.h"
#include "tools/lib/tiny_model.h"
#include "tools/lib/tiny_tokenizer.h"
#include "gtest/gtest.h"

namespace vla::tokenizer {
namespace {

constexpr char kSpace[] = "\xE2\x96\x81";  // "▁"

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

class TinyTokenizerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    auto proto = tools::TrainTinyTokenizer();
    ASSERT_TRUE(proto.ok()) << proto.status();
    proto_ = new std::string(*std::move(proto));
    auto t = Tokenizer::FromSerializedProto(*proto_);
    ASSERT_TRUE(t.ok()) << t.status();
    tok_ = t->release();
  }
  static void TearDownTestSuite() {
    delete tok_;
    delete proto_;
    tok_ = nullptr;
    proto_ = nullptr;
  }
  static std::string* proto_;
  static Tokenizer* tok_;
};
std::string* TinyTokenizerTest::proto_ = nullptr;
Tokenizer* TinyTokenizerTest::tok_ = nullptr;

TEST_F(TinyTokenizerTest, TrainingIsDeterministic) {
  auto again = tools::TrainTinyTokenizer();
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(*again == *proto_) << "two trainings on the fixed corpus differ";
}

TEST_F(TinyTokenizerTest, HasTheLlamaLayout) {
  EXPECT_EQ(tok_->vocab_size(), tools::kTinyTokenizerPieces);
  EXPECT_EQ(tok_->vocab_size() % 64, 0);
  EXPECT_EQ(tok_->bos_id(), 1);
  EXPECT_EQ(tok_->PieceToId("<unk>"), 0);
  EXPECT_EQ(tok_->PieceToId("<s>"), 1);
  EXPECT_EQ(tok_->PieceToId("</s>"), 2);
  EXPECT_EQ(tok_->PieceToId("<0x00>"), 3);
  EXPECT_EQ(tok_->PieceToId("<0x0A>"), 13);
  EXPECT_EQ(tok_->PieceToId("<0xFF>"), 258);
  EXPECT_GE(tok_->PieceToId(kSpace), 259);
  EXPECT_EQ(tok_->PieceToId("<PAD>"), -1);  // PAD lives only in the text model's vocabulary
  EXPECT_EQ(tok_->PieceToId("no-such-piece"), -1);
  // The action bins (the last 256 pieces) are ordinary pieces that decode to text (except "▁",
  // one of them here, which alone decodes to the stripped dummy prefix).
  const int space = tok_->PieceToId(kSpace);
  for (int id = tok_->vocab_size() - 256; id < tok_->vocab_size(); ++id) {
    if (id != space) EXPECT_FALSE(tok_->Decode({id}).empty()) << id;
  }
  EXPECT_EQ(tools::TinyOpenVlaConfig().action_vocab_size(), tok_->vocab_size());
}

TEST_F(TinyTokenizerTest, PromptIdsStartWithBosAndEndWithSpacePiece) {
  const std::string instr =
      "pick up the black bowl between the plate and the ramekin and place "
      "it on the plate";
  auto ids = tok_->OpenVlaPromptIds(instr);
  ASSERT_TRUE(ids.ok()) << ids.status();
  ASSERT_GE(ids->size(), 10u);
  EXPECT_EQ(ids->front(), 1);
  EXPECT_EQ(ids->back(), tok_->PieceToId(kSpace));
  for (size_t i = 1; i < ids->size(); ++i) {
    EXPECT_NE((*ids)[i], 0) << "unknown piece at " << i;
    EXPECT_NE((*ids)[i], 1) << "second BOS at " << i;
  }
  // The text between BOS and the final "▁" is the prompt; the "\n" is byte 0x0A (id 13).
  EXPECT_EQ(tok_->Decode(*ids), OpenVlaPromptText(instr) + " ");
  std::vector<int> body(ids->begin() + 1, ids->end() - 1);
  auto encoded = tok_->Encode(OpenVlaPromptText(instr));
  ASSERT_TRUE(encoded.ok());
  EXPECT_EQ(body, *encoded);
  EXPECT_NE(std::find(body.begin(), body.end(), 13), body.end());
  EXPECT_EQ(OpenVlaPromptText(instr),
            "In: What action should the robot take to " + instr + "?\nOut:");
}

TEST_F(TinyTokenizerTest, PromptLowercasesAndTrimsTheInstruction) {
  auto lower =
      tok_->OpenVlaPromptIds("put both the alphabet soup and the tomato sauce in the basket");
  auto mixed =
      tok_->OpenVlaPromptIds("  Put BOTH the Alphabet Soup and the Tomato Sauce in the Basket \n");
  ASSERT_TRUE(lower.ok());
  ASSERT_TRUE(mixed.ok());
  EXPECT_EQ(*lower, *mixed);
  EXPECT_EQ(OpenVlaPromptText(" Open The Drawer "),
            "In: What action should the robot take to open the drawer?\nOut:");
}

// The reference lower-cases with Python's str.lower(); the expected prompts are Python's output.
TEST_F(TinyTokenizerTest, PromptLowercasesNonAsciiAsPython) {
  struct Case {
    const char* instruction;
    const char* lower;  // instruction.lower() in Python 3.11
  };
  const Case cases[] = {
      {"Put the CRÈME BRÛLÉE on the ΠΙΆΤΟ", "put the crème brûlée on the πιάτο"},
      {"ΒΆΛΕ ΤΟ ΠΟΤΉΡΙ ΣΤΟ ΝΕΡΟΧΎΤΗ", "βάλε το ποτήρι στο νεροχύτη"},
      {"ΟΔΥΣΣΕΥΣ, ΣΤΟ ΣΠΊΤΙ.", "οδυσσευς, στο σπίτι."},  // final sigma before "," only
      {"İSTANBUL'DA", "i\xCC\x87stanbul'da"},            // U+0130 → "i" U+0307
      {"Open the DRAWER of the ÉTAGÈRE, ÜBER-Schrank, ΩΜΕΓΑ and ДОМ",
       "open the drawer of the étagère, über-schrank, ωμεγα and дом"},
  };
  for (const Case& c : cases) {
    const std::string want =
        std::string("In: What action should the robot take to ") + c.lower + "?\nOut:";
    EXPECT_EQ(OpenVlaPromptText(c.instruction), want);
    auto ids = tok_->OpenVlaPromptIds(c.instruction);
    auto lower_ids = tok_->OpenVlaPromptIds(c.lower);
    ASSERT_TRUE(ids.ok()) << ids.status();
    ASSERT_TRUE(lower_ids.ok()) << lower_ids.status();
    EXPECT_EQ(*ids, *lower_ids) << c.instruction;
    auto body = tok_->Encode(want);
    ASSERT_TRUE(body.ok());
    EXPECT_EQ(std::vector<int>(ids->begin() + 1, ids->end() - 1), *body) << c.instruction;
    EXPECT_EQ(tok_->Decode(*ids), want + " ");
  }
}

// Only ASCII whitespace is trimmed (the reference trims nothing; see OpenVlaPromptText).
TEST_F(TinyTokenizerTest, PromptKeepsNonAsciiWhitespace) {
  EXPECT_EQ(OpenVlaPromptText("\xC2\xA0Open\xE3\x80\x80"),
            "In: What action should the robot take to \xC2\xA0open\xE3\x80\x80?\nOut:");
  EXPECT_TRUE(tok_->OpenVlaPromptIds("\xC2\xA0").ok());  // U+00A0 alone is not "empty"
}

TEST_F(TinyTokenizerTest, InvalidUtf8InstructionIsAnError) {
  for (const std::string s : {std::string("pick up the \xFF bowl"), std::string("CR\xC3"),
                              std::string("\xED\xA0\x80"), std::string("\xC0\xAF")}) {
    auto ids = tok_->OpenVlaPromptIds(s);
    ASSERT_FALSE(ids.ok());
    EXPECT_EQ(ids.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(ids.status().message().find("UTF-8"), std::string::npos) << ids.status();
  }
  // The text-only builder keeps the bad bytes and lower-cases the rest.
  EXPECT_EQ(OpenVlaPromptText("PICK \xFF ΑΣ"),
            "In: What action should the robot take to pick \xFF ας?\nOut:");
}

TEST_F(TinyTokenizerTest, EmptyInstructionIsAnError) {
  for (const char* s : {"", " ", "\t\n  "}) {
    auto ids = tok_->OpenVlaPromptIds(s);
    EXPECT_FALSE(ids.ok()) << "\"" << s << "\"";
    EXPECT_EQ(ids.status().code(), absl::StatusCode::kInvalidArgument);
  }
}

TEST_F(TinyTokenizerTest, RoundTripsTextIncludingUnseenCharacters) {
  for (const std::string s :
       {"pick up the black bowl",
        "In: What action should the robot take to "
        "open the microwave?\nOut:",
        "Zürich, 東京 & 🦙: move 42 cm!", "two  spaces\tand a tab", "UPPER case Words"}) {
    auto ids = tok_->Encode(s);
    ASSERT_TRUE(ids.ok());
    for (int id : *ids) EXPECT_NE(id, 0) << "unk in \"" << s << "\"";  // byte fallback
    EXPECT_EQ(tok_->Decode(*ids), s);
  }
  // Digits are split one per piece.
  auto digits = tok_->Encode("12345");
  ASSERT_TRUE(digits.ok());
  EXPECT_GE(digits->size(), 5u);
}

TEST_F(TinyTokenizerTest, CorpusIsCoveredWithoutBytes) {
  // Every corpus sentence encodes with ordinary pieces only (ids above the byte range).
  const std::vector<std::string> corpus = tools::TinyTokenizerCorpus();
  ASSERT_GT(corpus.size(), 1000u);
  for (size_t i = 0; i < corpus.size(); i += 97) {
    auto ids = tok_->Encode(corpus[i]);
    ASSERT_TRUE(ids.ok());
    for (int id : *ids) EXPECT_GE(id, 259) << corpus[i];
  }
}

TEST_F(TinyTokenizerTest, MatchesLibSentencePiece) {
  auto ref = tools::SentencePieceReference::FromSerializedProto(*proto_);
  ASSERT_TRUE(ref.ok()) << ref.status();
  EXPECT_EQ((*ref)->vocab_size(), tok_->vocab_size());
  std::vector<std::string> texts = tools::TinyTokenizerCorpus();
  for (std::string& s : StressStrings(3000, 11)) texts.push_back(std::move(s));
  texts.push_back("");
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

// The tiny tokenizer padded to Llama-2's 32000 pieces with UNUSED pieces (the tokenizer of the
// openvla-7b config-only model directory, tools/lib/tiny_model.h): every text gets the ids the
// unpadded model gives it, in this tokenizer and in libsentencepiece, and no padding id.
TEST_F(TinyTokenizerTest, PaddedTo32000PiecesEncodesTheSameIds) {
  auto padded_proto = tools::PaddedTinyTokenizer(tools::kLlama2TokenizerPieces);
  ASSERT_TRUE(padded_proto.ok()) << padded_proto.status();
  auto padded = Tokenizer::FromSerializedProto(*padded_proto);
  ASSERT_TRUE(padded.ok()) << padded.status();
  EXPECT_EQ((*padded)->vocab_size(), 32000);
  EXPECT_EQ((*padded)->vocab_size(), tools::OpenVla7bConfig().action_vocab_size());
  EXPECT_EQ((*padded)->bos_id(), tok_->bos_id());
  auto ref = tools::SentencePieceReference::FromSerializedProto(*padded_proto);
  ASSERT_TRUE(ref.ok()) << ref.status();
  EXPECT_EQ((*ref)->vocab_size(), 32000);

  std::vector<std::string> texts = tools::TinyTokenizerCorpus();
  for (std::string& s : StressStrings(2000, 5)) texts.push_back(std::move(s));
  texts.push_back("<unused_1024> <unused_31999>");  // the padding's own text
  int mismatches = 0;
  for (const std::string& text : texts) {
    auto expected = tok_->Encode(text);
    auto ours = (*padded)->Encode(text);
    auto theirs = (*ref)->Encode(text);
    ASSERT_TRUE(expected.ok() && ours.ok() && theirs.ok()) << text;
    if ((*ours != *expected || *theirs != *expected) && ++mismatches <= 5) {
      ADD_FAILURE() << "padded tokenizer encodes \"" << text << "\" differently";
    }
    for (int id : *ours) EXPECT_LT(id, tools::kTinyTokenizerPieces) << text;
  }
  EXPECT_EQ(mismatches, 0) << "of " << texts.size() << " strings";
  for (const char* instruction :
       {"pick up the red bowl and place it on the plate", "Open the top drawer of the cabinet",
        "put both the ketchup and the milk in the basket"}) {
    auto expected = tok_->OpenVlaPromptIds(instruction);
    auto ours = (*padded)->OpenVlaPromptIds(instruction);
    ASSERT_TRUE(expected.ok() && ours.ok()) << instruction;
    EXPECT_EQ(*ours, *expected) << instruction;
  }
}

TEST(PaddedTinyTokenizerTest, FewerPiecesThanTheTinyModelIsAnError) {
  EXPECT_EQ(tools::PaddedTinyTokenizer(tools::kTinyTokenizerPieces - 1).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(TokenizerLoadTest, RejectsGarbage) {
  EXPECT_FALSE(Tokenizer::FromSerializedProto("not a model").ok());
  EXPECT_FALSE(Tokenizer::FromFile("/nonexistent/tokenizer.model").ok());
}

}  // namespace
}  // namespace vla::tokenizer
