// Parsing of the PolicyService requests on the server: a string field that is not UTF-8 does not
// fail the parse, so that the service can answer INVALID_ARGUMENT naming the field.
//
// Why: proto3 `string` fields are UTF-8 checked when the generated code parses them, and gRPC's
// callback server answers any request it cannot parse with UNIMPLEMENTED and an empty message
// (CallbackUnaryHandler; a stream read just fails, which looks like a half-close). Declaring the
// fields `bytes` would change the API; protobuf editions' `utf8_validation = NONE` does not exist
// in Debian's protobuf 3.21. gRPC's extension point for message (de)serialization is
// grpc::SerializationTraits: the specializations below parse as usual and, only when that fails,
// again with ParseKeepingInvalidUtf8. The service then rejects the request explicitly
// (CheckUtf8 over InvalidUtf8FieldPath, server/proto_convert.cc). Every other malformed message
// still fails.
//
// protoc's gRPC plugin includes this header from policy.grpc.pb.h (additional_header_includes,
// proto/CMakeLists.txt), so every translation unit that instantiates the generated service or
// stubs sees the specializations. Serialization is unchanged.
#pragma once

#include <grpcpp/impl/codegen/proto_buffer_reader.h>
#include <grpcpp/impl/codegen/proto_utils.h>

#include <string>
#include <string_view>

#include "vla/v1/policy.pb.h"

namespace vla::v1 {

// Parses `wire` into `msg` (cleared first) like ParseFromString, except that a string field (at
// any depth) whose bytes are not UTF-8 keeps those bytes instead of failing the parse. false:
// `wire` is not a well-formed message of that type. `msg` is what protobuf's parse would give,
// the invalid bytes included, with one exception that keeps InvalidUtf8FieldPath(*msg) non-empty
// whenever the wire holds an invalid string: when later values replaced every such string (the
// same field again, another member of its oneof), `msg` holds the fields up to the first one.
bool ParseKeepingInvalidUtf8(std::string_view wire, google::protobuf::Message* msg);

// The dotted path ("session_id", "step.session_id", "unnorm_keys") of the first string field, in
// field-number order and depth first, whose value is not valid UTF-8 (RFC 3629: no overlong
// forms, surrogates or code points above U+10FFFF); empty when every string is valid.
std::string InvalidUtf8FieldPath(const google::protobuf::Message& msg);

bool IsValidUtf8(std::string_view s);

// grpc::SerializationTraits for a request type: the standard protobuf traits, except for the
// fallback parse described above.
template <typename T>
class RequestSerializationTraits {
 public:
  static grpc::Status Serialize(const T& msg, grpc::ByteBuffer* bb, bool* own_buffer) {
    return grpc::GenericSerialize<grpc::ProtoBufferWriter, T>(msg, bb, own_buffer);
  }

  static grpc::Status Deserialize(grpc::ByteBuffer* buffer, T* msg) {
    if (buffer == nullptr) return grpc::Status(grpc::StatusCode::INTERNAL, "No payload");
    bool ok = false;
    {
      grpc::ProtoBufferReader reader(buffer);
      if (!reader.status().ok()) return reader.status();
      ok = msg->ParseFromZeroCopyStream(&reader);
    }
    if (!ok) {
      std::string wire;
      grpc::ProtoBufferReader reader(buffer);
      const void* data = nullptr;
      int size = 0;
      while (reader.Next(&data, &size)) wire.append(static_cast<const char*>(data), size);
      ok = reader.status().ok() && ParseKeepingInvalidUtf8(wire, msg);
    }
    buffer->Clear();
    return ok ? grpc::Status::OK
              : grpc::Status(grpc::StatusCode::INTERNAL, "Failed to parse the request message");
  }
};

}  // namespace vla::v1

namespace grpc {
#define VLA_REQUEST_TRAITS(T) \
  template <>                 \
  class SerializationTraits<T> : public vla::v1::RequestSerializationTraits<T> {};
VLA_REQUEST_TRAITS(vla::v1::PredictRequest)
VLA_REQUEST_TRAITS(vla::v1::StartEpisodeRequest)
VLA_REQUEST_TRAITS(vla::v1::StepRequest)
VLA_REQUEST_TRAITS(vla::v1::EndEpisodeRequest)
VLA_REQUEST_TRAITS(vla::v1::StreamEpisodeRequest)
#undef VLA_REQUEST_TRAITS
}  // namespace grpc
