// An in-process fake vla.v1.PolicyService for client tests. It follows the wire contract of
// vla/v1/policy.proto (timestep rules, retries, error codes and the words their messages
// name, one reply per stream message, ended sessions are NOT_FOUND) but computes nothing:
// actions come from the image mean, reuse counts from the timestep.
#ifndef VLA_TESTS_E2E_FAKE_POLICY_SERVICE_H_
#define VLA_TESTS_E2E_FAKE_POLICY_SERVICE_H_

#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <map>
#include <mutex>
#include <opencv2/core.hpp>
#include <string>

#include "absl/strings/str_cat.h"
#include "clients/synthetic_episode.h"
#include "vla/v1/policy.grpc.pb.h"

namespace vla::testing {

inline constexpr char kFakeUnnormKey[] = "bridge_orig";

inline grpc::Status Invalid(const std::string& msg) {
  return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, msg);
}

// True for a PNG whose IHDR claims more than 8192 pixels in either dimension: such files are
// rejected before decoding, as the real server must.
inline bool PngHeaderTooLarge(const std::string& bytes) {
  if (bytes.size() < 24 || bytes.compare(0, 8, std::string("\x89PNG\r\n\x1a\n", 8)) != 0) {
    return false;
  }
  const auto be32 = [&](size_t at) {
    return static_cast<uint32_t>(static_cast<unsigned char>(bytes[at])) << 24 |
           static_cast<uint32_t>(static_cast<unsigned char>(bytes[at + 1])) << 16 |
           static_cast<uint32_t>(static_cast<unsigned char>(bytes[at + 2])) << 8 |
           static_cast<uint32_t>(static_cast<unsigned char>(bytes[at + 3]));
  };
  return be32(16) > 8192 || be32(20) > 8192;
}

// Validates an image like the real server must (without resizing); returns its mean value.
inline grpc::Status CheckImage(const vla::v1::Image& image, double* mean) {
  cv::Mat rgb;
  switch (image.data_case()) {
    case vla::v1::Image::kEncoded:
      if (PngHeaderTooLarge(image.encoded())) return Invalid("image: PNG too large");
      rgb = clients::DecodeToRgb(image.encoded());
      if (rgb.empty()) return Invalid("image: cannot decode as JPEG or PNG");
      break;
    case vla::v1::Image::kRaw: {
      const vla::v1::RawImage& raw = image.raw();
      if (raw.width() <= 0 || raw.height() <= 0 ||
          raw.rgb().size() != static_cast<size_t>(raw.width()) * raw.height() * 3) {
        return Invalid("image: raw rgb size does not match width x height x 3");
      }
      rgb = cv::Mat(raw.height(), raw.width(), CV_8UC3, const_cast<char*>(raw.rgb().data()));
      break;
    }
    case vla::v1::Image::DATA_NOT_SET:
      return Invalid("image: missing");
  }
  *mean = cv::mean(rgb)[0];
  return grpc::Status::OK;
}

class FakePolicyService final : public vla::v1::PolicyService::Service {
 public:
  grpc::Status GetModelInfo(grpc::ServerContext*, const vla::v1::GetModelInfoRequest*,
                            vla::v1::GetModelInfoResponse* resp) override {
    resp->set_model_name("fake");
    resp->set_model_dir("/nowhere");
    resp->set_device("cpu");
    resp->set_vision_dim(2176);
    resp->set_llm_hidden_dim(4096);
    resp->set_num_layers(32);
    resp->set_num_heads(32);
    resp->set_vocab_size(32064);
    resp->set_prompt_template("In: What action should the robot take to {instruction}?\nOut:");
    resp->add_unnorm_keys(kFakeUnnormKey);
    resp->set_default_unnorm_key(kFakeUnnormKey);
    resp->set_action_dim(7);
    resp->set_num_visual_tokens(256);
    resp->set_image_size(224);
    resp->set_default_policy(vla::v1::POLICY_INFOENTROPY);
    return grpc::Status::OK;
  }

  grpc::Status Predict(grpc::ServerContext*, const vla::v1::PredictRequest* req,
                       vla::v1::PredictResponse* resp) override {
    if (grpc::Status s = CheckText(req->instruction(), req->unnorm_key()); !s.ok()) return s;
    double mean;
    if (grpc::Status s = CheckImage(req->image(), &mean); !s.ok()) return s;
    vla::v1::StepResponse step = MakeStep(0, mean);
    *resp->mutable_action() = step.action();
    *resp->mutable_tokens() = step.tokens();
    *resp->mutable_stats() = step.stats();
    return grpc::Status::OK;
  }

  grpc::Status StartEpisode(grpc::ServerContext*, const vla::v1::StartEpisodeRequest* req,
                            vla::v1::StartEpisodeResponse* resp) override {
    if (grpc::Status s = CheckText(req->instruction(), req->unnorm_key()); !s.ok()) return s;
    std::lock_guard<std::mutex> lock(mu_);
    const std::string id =
        absl::StrCat("0000000000000000000000000000", absl::Hex(next_id_++, absl::kZeroPad4));
    sessions_[id] = Session();
    resp->set_session_id(id);
    resp->set_prompt_length(1 + 256 + 20);
    resp->set_text_tokens(20);
    resp->set_policy(req->policy() == vla::v1::POLICY_UNSPECIFIED ? vla::v1::POLICY_INFOENTROPY
                                                                  : req->policy());
    last_params_ = req->params();
    return grpc::Status::OK;
  }

  grpc::Status Step(grpc::ServerContext*, const vla::v1::StepRequest* req,
                    vla::v1::StepResponse* resp) override {
    return DoStep(*req, req->session_id(), resp);
  }

  grpc::Status EndEpisode(grpc::ServerContext*, const vla::v1::EndEpisodeRequest* req,
                          vla::v1::EndEpisodeResponse* resp) override {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = sessions_.find(req->session_id());
    if (it == sessions_.end()) {
      return grpc::Status(grpc::StatusCode::NOT_FOUND, "session not found");
    }
    resp->set_session_id(req->session_id());
    resp->set_steps(it->second.steps);
    resp->set_mean_reuse_ratio(it->second.steps ? it->second.reuse_sum / it->second.steps : 0);
    sessions_.erase(it);
    return grpc::Status::OK;
  }

  grpc::Status StreamEpisode(
      grpc::ServerContext* ctx,
      grpc::ServerReaderWriter<vla::v1::StreamEpisodeResponse, vla::v1::StreamEpisodeRequest>*
          stream) override {
    vla::v1::StreamEpisodeRequest msg;
    if (!stream->Read(&msg)) return grpc::Status::OK;
    if (!msg.has_start()) return Invalid("stream: first message must be `start`");
    vla::v1::StreamEpisodeResponse reply;
    if (grpc::Status s = StartEpisode(ctx, &msg.start(), reply.mutable_started()); !s.ok()) {
      return s;
    }
    const std::string session = reply.started().session_id();
    stream->Write(reply);
    while (stream->Read(&msg)) {
      if (!msg.has_step()) return Invalid("stream: later messages must be `step`");
      reply.Clear();
      if (grpc::Status s = DoStep(msg.step(), session, reply.mutable_step()); !s.ok()) {
        EraseSession(session);
        return s;
      }
      stream->Write(reply);
    }
    EraseSession(session);
    return grpc::Status::OK;
  }

  vla::v1::ReuseParams last_params() {
    std::lock_guard<std::mutex> lock(mu_);
    return last_params_;
  }

 private:
  struct Session {
    int64_t last = -1;
    vla::v1::StepResponse last_reply;
    uint32_t steps = 0;
    double reuse_sum = 0;
  };

  static grpc::Status CheckText(const std::string& instruction, const std::string& key) {
    if (instruction.empty()) return Invalid("instruction is empty");
    if (!key.empty() && key != kFakeUnnormKey) return Invalid("unknown unnorm_key \"" + key + "\"");
    return grpc::Status::OK;
  }

  static vla::v1::StepResponse MakeStep(uint32_t t, double mean) {
    vla::v1::StepResponse r;
    r.set_timestep(t);
    for (int i = 0; i < 7; ++i) {
      r.add_action(static_cast<float>(mean / 255.0 - 0.5 + 0.01 * i));
      r.add_tokens(31744 + static_cast<int>(t % 200) + i);
    }
    const uint32_t reused = t == 0 ? 0 : 100 + t;
    vla::v1::StepStats* s = r.mutable_stats();
    s->set_reused_tokens(reused);
    s->set_recomputed_tokens(256 - reused);
    s->set_full_prefill_flops(4'000'000'000'000ULL);
    s->set_prefill_flops(4'000'000'000'000ULL - reused * 10'000'000'000ULL);
    s->set_reuse_ratio(reused / 256.0);
    for (const char* stage :
         {"queue", "decode_image", "vision", "selection", "prefill", "decode", "total"}) {
      (*s->mutable_durations_ms())[stage] = 1.5;
    }
    for (uint32_t i = 0; i < reused; ++i) r.add_reused_token_indices(i);
    return r;
  }

  grpc::Status DoStep(const vla::v1::StepRequest& req, const std::string& session_id,
                      vla::v1::StepResponse* resp) {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = sessions_.find(session_id);
    if (it == sessions_.end()) {
      return grpc::Status(grpc::StatusCode::NOT_FOUND, "session not found");
    }
    Session& s = it->second;
    if (s.last >= 0 && req.timestep() == static_cast<uint64_t>(s.last)) {
      *resp = s.last_reply;
      return grpc::Status::OK;
    }
    if (static_cast<int64_t>(req.timestep()) != s.last + 1) {
      return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION,
                          absl::StrCat("timestep ", req.timestep(), ", expected ", s.last + 1));
    }
    double mean;
    if (grpc::Status st = CheckImage(req.image(), &mean); !st.ok()) return st;
    *resp = MakeStep(req.timestep(), mean);
    resp->set_session_id(session_id);
    s.last = req.timestep();
    s.last_reply = *resp;
    ++s.steps;
    s.reuse_sum += resp->stats().reuse_ratio();
    return grpc::Status::OK;
  }

  void EraseSession(const std::string& id) {
    std::lock_guard<std::mutex> lock(mu_);
    sessions_.erase(id);
  }

  std::mutex mu_;
  std::map<std::string, Session> sessions_;
  uint32_t next_id_ = 1;
  vla::v1::ReuseParams last_params_;
};

}  // namespace vla::testing

#endif  // VLA_TESTS_E2E_FAKE_POLICY_SERVICE_H_
