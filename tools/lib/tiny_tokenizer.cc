#include "tools/lib/tiny_tokenizer.h"

// SentencePiece's header declares `namespace absl { using std::string_view; }`, which clashes
// with Debian's Abseil (see sentencepiece_reference.cc); its namespace is renamed for the include.
#define absl vla_spm_absl
#include <sentencepiece_trainer.h>
#undef absl

#include <memory>
#include <string_view>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "engine/core/status_macros.h"
#include "engine/tokenizer/tokenizer.h"
#include "tools/lib/sentencepiece_model_proto.h"

namespace vla::tools {
namespace {

constexpr std::string_view kSpacePiece = "\xE2\x96\x81";  // "▁"

// Word lists in the style of LIBERO / Bridge / RT-1 task instructions, "|"-separated.
constexpr char kColors[] =
    "black|white|red|green|blue|yellow|orange|purple|pink|brown|gray|silver|golden|wooden"
    "|metal|plastic|glass|small|large|tall|short|empty|striped|dotted|shiny|dark|light"
    "|ceramic|paper|rubber|checkered";
constexpr char kObjects[] =
    "bowl|plate|ramekin|mug|cup|spoon|fork|knife|pot|frying pan|kettle|moka pot|wine bottle"
    "|ketchup|alphabet soup|tomato sauce|cream cheese|butter|milk|orange juice"
    "|chocolate pudding|bbq sauce|salad dressing|cookie box|book|caddy|tray|towel|cloth"
    "|sponge|carrot|eggplant|corn|banana|apple|lemon|potato|mushroom|pepper|block|cube|can"
    "|bottle|jar|lid|marker|toy|stapler|scissors|brush|ladle|spatula|whisk|tongs|grater"
    "|strainer|colander|teapot|coffee|sugar|salt|cereal|soda|sandwich|cheese|grapes"
    "|strawberry|watermelon|pineapple|cucumber|broccoli|onion|garlic|sushi|donut|croissant"
    "|chips|cookie|candy|chocolate|napkin|glove|sock|shoe|hat|pillow|blanket|remote|phone"
    "|keyboard|mouse|calculator|pencil|crayon|eraser|notebook|envelope|clock|lamp|vase"
    "|candle|flower|leaf|stone|shell|ball|duck|dinosaur|elephant|giraffe|monkey|rabbit"
    "|turtle|octopus|zebra";
constexpr char kReceptacles[] =
    "basket|plate|tray|bowl|drawer|cabinet|microwave|stove|sink|wine rack|shelf|table"
    "|counter|box|bag|bin|cutting board|dish rack|oven|fridge|pan|pot|container|desk|chair"
    "|stool|bucket|crate";
constexpr char kPositions[] =
    "left|right|middle|front|back|top|bottom|corner|edge|center|far|near|upper|lower|second";
constexpr char kPrepositions[] =
    "on|in|into|onto|next to|behind|under|inside|beside|in front of|above|near|on top of";
constexpr char kVerbs[] =
    "pick up|grab|take|lift|move|push|pull|slide|carry|bring|put|place|drop|stack|flip"
    "|rotate|turn|knock over|wipe|sweep|hand over|fetch|get|hold|shake";
constexpr char kActions[] =
    "open the top drawer of the cabinet|close the bottom drawer|turn on the stove"
    "|turn off the faucet|open the microwave|close the microwave door|open the fridge"
    "|fold the cloth|unfold the towel|wipe the table with the sponge"
    "|sweep the crumbs into the dustpan|put the lid on the pot|press the button"
    "|water the plant|pour the water into the cup|stir the soup with the spoon"
    "|hang the towel on the hook|plug in the charger|unplug the lamp|straighten the chair"
    "|sort the blocks by color|line up the cans|empty the basket|fill the kettle"
    "|set the table|clean up the desk|open the jar|screw the cap onto the bottle"
    "|zip the bag|throw away the wrapper";

std::vector<std::string> Split(const char* list) {
  std::vector<std::string> out;
  for (absl::string_view w : absl::StrSplit(list, '|')) out.emplace_back(w);
  return out;
}

}  // namespace

std::vector<std::string> TinyTokenizerCorpus() {
  const std::vector<std::string> colors = Split(kColors), objects = Split(kObjects),
                                 receptacles = Split(kReceptacles), positions = Split(kPositions),
                                 prepositions = Split(kPrepositions), verbs = Split(kVerbs),
                                 actions = Split(kActions);
  std::vector<std::string> out;
  // Pick-and-place style instructions; different strides walk each list in a different order.
  const size_t n = 3000;
  for (size_t i = 0; i < n; ++i) {
    const std::string& c1 = colors[(i * 7) % colors.size()];
    const std::string& c2 = colors[(i * 11 + 3) % colors.size()];
    const std::string& o1 = objects[(i * 13) % objects.size()];
    const std::string& o2 = objects[(i * 17 + 5) % objects.size()];
    const std::string& r = receptacles[(i * 5) % receptacles.size()];
    const std::string& pos = positions[(i * 3) % positions.size()];
    const std::string& prep = prepositions[(i * 19) % prepositions.size()];
    const std::string& verb = verbs[i % verbs.size()];
    std::string s;
    switch (i % 6) {
      case 0:
        s = absl::StrCat(verb, " the ", c1, " ", o1, " and place it ", prep, " the ", r);
        break;
      case 1:
        s = absl::StrCat(verb, " the ", c1, " ", o1, " between the ", o2, " and the ", r,
                         " and place it on the ", r);
        break;
      case 2:
        s = absl::StrCat("put both the ", o1, " and the ", o2, " in the ", r);
        break;
      case 3:
        s = absl::StrCat(verb, " the ", o1, " to the ", pos, " side of the ", r);
        break;
      case 4:
        s = absl::StrCat(verb, " the ", c1, " ", o1, " ", prep, " the ", c2, " ", o2);
        break;
      case 5:
        s = absl::StrCat(actions[(i / 6) % actions.size()], " and then ", verb, " the ", o1);
        break;
    }
    // Digits are split into single pieces; give the trainer some to see.
    if (i % 50 == 7) absl::StrAppend(&s, " ", i % 10, " times");
    if (i % 4 == 0) {
      out.push_back(absl::StrCat("In: What action should the robot take to ", s, "?"));
      out.push_back("Out:");
    } else {
      out.push_back(std::move(s));
    }
  }
  for (const std::string& a : actions) {
    out.push_back(absl::StrCat("In: What action should the robot take to ", a, "?"));
  }
  return out;
}

namespace {

class VectorIterator : public sentencepiece::SentenceIterator {
 public:
  explicit VectorIterator(const std::vector<std::string>* v) : v_(v) {}
  bool done() const override { return i_ >= v_->size(); }
  void Next() override { ++i_; }
  const std::string& value() const override { return (*v_)[i_]; }
  sentencepiece::util::Status status() const override { return {}; }

 private:
  const std::vector<std::string>* v_;
  size_t i_ = 0;
};

}  // namespace

absl::StatusOr<std::string> TrainTinyTokenizer() {
  const std::vector<std::string> corpus = TinyTokenizerCorpus();
  VectorIterator it(&corpus);
  const std::string args =
      absl::StrCat("--model_type=bpe --vocab_size=", kTinyTokenizerPieces,
                   " --hard_vocab_limit=true --byte_fallback=true --split_digits=true"
                   " --add_dummy_prefix=true --normalization_rule_name=identity"
                   " --remove_extra_whitespaces=false --allow_whitespace_only_pieces=true"
                   " --character_coverage=1.0 --unk_id=0 --bos_id=1 --eos_id=2 --pad_id=-1"
                   " --num_threads=1 --shuffle_input_sentence=false --input_sentence_size=0"
                   " --max_sentencepiece_length=16 --minloglevel=2");
  std::string model;
  const sentencepiece::util::Status s =
      sentencepiece::SentencePieceTrainer::Train(args, &it, &model);
  if (!s.ok()) {
    return absl::InternalError(absl::StrCat("tiny tokenizer training failed: ", s.ToString()));
  }
  // The model must load in the engine's own tokenizer, with the Llama-like layout.
  absl::StatusOr<std::unique_ptr<tokenizer::Tokenizer>> tok =
      tokenizer::Tokenizer::FromSerializedProto(model);
  if (!tok.ok()) {
    return absl::InternalError(
        absl::StrCat("tiny tokenizer does not load: ", tok.status().ToString()));
  }
  if ((*tok)->vocab_size() != kTinyTokenizerPieces) {
    return absl::InternalError(absl::StrCat("tiny tokenizer has ", (*tok)->vocab_size(),
                                            " pieces, expected ", kTinyTokenizerPieces));
  }
  if ((*tok)->PieceToId(kSpacePiece) < 0) {
    return absl::InternalError("tiny tokenizer has no \"\xE2\x96\x81\" piece");
  }
  return model;
}

absl::StatusOr<std::string> PaddedTinyTokenizer(int pieces) {
  if (pieces < kTinyTokenizerPieces) {
    return absl::InvalidArgumentError(absl::StrCat("padded tokenizer: ", pieces,
                                                   " pieces is fewer than the tiny model's ",
                                                   kTinyTokenizerPieces));
  }
  ASSIGN_OR_RETURN(std::string model, TrainTinyTokenizer());
  std::vector<SpPiece> unused;
  unused.reserve(pieces - kTinyTokenizerPieces);
  for (int id = kTinyTokenizerPieces; id < pieces; ++id) {
    unused.push_back({absl::StrCat("<unused_", id, ">"), 0.0f, SpPieceType::kUnused});
  }
  model = AppendPieces(std::move(model), unused, pieces);
  absl::StatusOr<std::unique_ptr<tokenizer::Tokenizer>> tok =
      tokenizer::Tokenizer::FromSerializedProto(model);
  if (!tok.ok()) {
    return absl::InternalError(
        absl::StrCat("padded tokenizer does not load: ", tok.status().ToString()));
  }
  if ((*tok)->vocab_size() != pieces) {
    return absl::InternalError(
        absl::StrCat("padded tokenizer has ", (*tok)->vocab_size(), " pieces, expected ", pieces));
  }
  return model;
}

}  // namespace vla::tools
