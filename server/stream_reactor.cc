// StreamEpisode: one episode per bidirectional stream. Strictly one operation in flight at a
// time (read → job → write → read ...), so no two callbacks race; the reactor finishes only
// when no job is pending, which keeps it alive until every callback has run.
#include <chrono>
#include <mutex>

#include "absl/strings/str_cat.h"
#include "server/policy_service.h"

namespace vla::server {
namespace {
using Clock = std::chrono::steady_clock;
namespace pb = vla::v1;

class StreamReactor final
    : public grpc::ServerBidiReactor<pb::StreamEpisodeRequest, pb::StreamEpisodeResponse> {
 public:
  // `identity`: the caller's (PolicyServiceImpl::Identify); an error finishes the stream at once.
  StreamReactor(PolicyServiceImpl* service, absl::StatusOr<std::string> identity)
      : service_(service) {
    if (!identity.ok()) {
      EndAndFinish(identity.status());
      return;
    }
    identity_ = std::move(*identity);
    StartRead(&request_);
  }

  void OnReadDone(bool ok) override {
    if (!ok) {  // client half-closed (or the call broke): end the episode
      EndAndFinish(absl::OkStatus());
      return;
    }
    if (absl::Status s = CheckUtf8(request_); !s.ok()) return EndAndFinish(s);
    if (session_id_.empty()) {
      if (!request_.has_start()) {
        return EndAndFinish(absl::InvalidArgumentError("the first stream message must carry `start`"));
      }
      auto config = service_->ToEpisodeConfig(request_.start());
      if (!config.ok()) return EndAndFinish(config.status());
      config->owner = identity_;
      service_->worker()->SubmitStart(std::move(*config), [this](absl::StatusOr<StartReply> r) {
        if (!r.ok()) return EndAndFinish(r.status());
        session_id_ = r->session_id;
        response_.Clear();
        FillStartResponse(*r, response_.mutable_started());
        StartWrite(&response_);
      });
      return;
    }
    if (!request_.has_step()) {
      return EndAndFinish(absl::InvalidArgumentError("stream messages after the first must carry `step`"));
    }
    const pb::StepRequest& step = request_.step();
    if (!step.session_id().empty() && step.session_id() != session_id_) {
      return EndAndFinish(absl::InvalidArgumentError(
          absl::StrCat("session_id ", step.session_id(), " is not this stream's session")));
    }
    const auto received = Clock::now();
    double decode_ms = 0;
    auto frame = service_->ToFrame(step.image(), &decode_ms);
    if (!frame.ok()) return EndAndFinish(frame.status());
    service_->worker()->SubmitStep(session_id_, static_cast<int>(step.timestep()), std::move(*frame),
                                   decode_ms, received, [this](absl::StatusOr<StepReply> r) {
                                     if (!r.ok()) return EndAndFinish(r.status());
                                     response_.Clear();
                                     FillStepResponse(*r, response_.mutable_step());
                                     StartWrite(&response_);
                                   }, identity_);
  }

  void OnWriteDone(bool ok) override {
    if (!ok) return EndAndFinish(absl::CancelledError("stream broken while writing"));
    request_.Clear();
    StartRead(&request_);
  }

  void OnDone() override { delete this; }

 private:
  void EndAndFinish(absl::Status status) {
    RecordRpc("StreamEpisode", status, service_->metrics());
    if (session_id_.empty()) {
      Finish(ToGrpcStatus(status));
      return;
    }
    const std::string id = session_id_;
    session_id_.clear();
    service_->worker()->SubmitEnd(id, [this, status](absl::StatusOr<EndReply>) {
      Finish(ToGrpcStatus(status));
    }, identity_);
  }

  PolicyServiceImpl* service_;
  pb::StreamEpisodeRequest request_;
  pb::StreamEpisodeResponse response_;
  std::string session_id_;
  std::string identity_;
};

}  // namespace

grpc::ServerBidiReactor<pb::StreamEpisodeRequest, pb::StreamEpisodeResponse>*
PolicyServiceImpl::StreamEpisode(grpc::CallbackServerContext* ctx) {
  return new StreamReactor(this, Identify(*ctx));
}

}  // namespace vla::server
