// The episode layer's request and reply types (episode/episode_types.h) as the transports of
// server/ name them: vla::server::EpisodeConfig is vla::episode::EpisodeConfig.
#pragma once

#include "episode/episode_types.h"
#include "episode/episodes.h"

namespace vla::server {

using episode::DecodeModeName;
using episode::EndReply;
using episode::EpisodeConfig;
using episode::IsValidSessionId;
using episode::NewSessionId;
using episode::StartReply;
using episode::StepReply;

}  // namespace vla::server
