// vla-llama2-tokenizer-from-json --in tokenizer.json --out tokenizer.model
//
// Converts a Hugging Face tokenizer.json of a Llama-2 style BPE tokenizer into a SentencePiece
// tokenizer.model (tools/lib/hf_tokenizer_json.h), then checks that it loads.
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "engine/checkpoint/safetensors_writer.h"
#include "engine/core/program_usage.h"
#include "engine/tokenizer/tokenizer.h"
#include "tools/lib/hf_tokenizer_json.h"

ABSL_FLAG(std::string, in, "", "Hugging Face tokenizer.json");
ABSL_FLAG(std::string, out, "", "SentencePiece model to write");

int main(int argc, char** argv) {
  vla::SetProgramUsage("vla-llama2-tokenizer-from-json --in tokenizer.json --out FILE");
  absl::ParseCommandLine(argc, argv);
  const std::string in = absl::GetFlag(FLAGS_in), out = absl::GetFlag(FLAGS_out);
  if (in.empty() || out.empty()) {
    std::cerr << "vla-llama2-tokenizer-from-json: --in and --out are required\n";
    return 2;
  }
  std::ifstream f(in, std::ios::binary);
  if (!f) {
    std::cerr << "vla-llama2-tokenizer-from-json: cannot read " << in << "\n";
    return 1;
  }
  std::stringstream text;
  text << f.rdbuf();
  vla::tools::HfConversionReport report;
  const absl::StatusOr<std::string> model =
      vla::tools::SentencePieceModelFromHfTokenizerJson(text.str(), &report);
  if (!model.ok()) {
    std::cerr << "vla-llama2-tokenizer-from-json: " << model.status() << "\n";
    return 1;
  }
  const auto loaded = vla::tokenizer::Tokenizer::FromSerializedProto(*model);
  if (!loaded.ok()) {
    std::cerr << "vla-llama2-tokenizer-from-json: converted model does not load: "
              << loaded.status() << "\n";
    return 1;
  }
  if (const absl::Status s = vla::checkpoint::WriteFileAtomically(out, *model); !s.ok()) {
    std::cerr << "vla-llama2-tokenizer-from-json: " << s << "\n";
    return 1;
  }
  std::cout << "wrote " << out << ": " << report.pieces << " pieces, " << report.merges
            << " merges, " << report.merged_pieces << " merged pieces, "
            << report.skipped_added_tokens << " added token(s) outside the vocabulary skipped\n";
  if (report.non_contiguous_pieces > 0 || report.unreachable_pieces > 0) {
    std::cerr << "warning: " << report.non_contiguous_pieces
              << " piece(s) with non-consecutive merges and " << report.unreachable_pieces
              << " unreachable piece(s): encodings may differ from Hugging Face's\n";
  }
  return 0;
}
