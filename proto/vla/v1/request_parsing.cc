#include "vla/v1/request_parsing.h"

#include <google/protobuf/descriptor.h>
#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/wire_format_lite.h>

#include <memory>
#include <vector>

namespace vla::v1 {
namespace {
using google::protobuf::FieldDescriptor;
using google::protobuf::Message;
using google::protobuf::Reflection;
using google::protobuf::internal::WireFormatLite;
using google::protobuf::io::CodedInputStream;

constexpr int kMaxDepth = 64;  // protobuf's own default recursion limit is 100

// Reads the length of a length-delimited value at wire[at] exactly as protobuf's parser does
// (ReadSize in parse_context.h): at most 5 bytes, the 5th below 8, the value at most
// INT32_MAX - 16. CodedInputStream::ReadVarint32 is laxer (up to 10 bytes, high bits dropped):
// it read `0x80 0x80 0x80 0x80 0x80 0x3b` as 0 where protobuf refuses the message.
bool ReadSizeLikeProtobuf(std::string_view wire, int at, uint32_t* size, int* bytes) {
  uint64_t value = 0;
  for (int i = 0; i < 5; ++i) {
    if (at + i >= static_cast<int>(wire.size())) return false;
    const auto b = static_cast<uint8_t>(wire[at + i]);
    if (i == 4 && b >= 8) return false;
    value |= static_cast<uint64_t>(b & 0x7f) << (7 * i);
    if (b < 0x80) {
      if (value > static_cast<uint64_t>(INT32_MAX) - 16) return false;
      *size = static_cast<uint32_t>(value);
      *bytes = i + 1;
      return true;
    }
  }
  return false;  // unreachable: the 5th byte is < 8, so it ends the varint
}

// Skips the value of one field whose tag was just read from `wire`; `payload` receives a
// length-delimited value. false on a malformed value.
bool SkipValue(CodedInputStream& in, uint32_t tag, std::string_view wire,
               std::string_view* payload) {
  if (WireFormatLite::GetTagWireType(tag) != WireFormatLite::WIRETYPE_LENGTH_DELIMITED) {
    return WireFormatLite::SkipField(&in, tag);  // varints, fixed, groups (as unknown fields)
  }
  uint32_t n;
  int size_bytes;
  if (!ReadSizeLikeProtobuf(wire, in.CurrentPosition(), &n, &size_bytes)) return false;
  if (!in.Skip(size_bytes)) return false;
  const int at = in.CurrentPosition();
  if (!in.Skip(static_cast<int>(n))) return false;
  *payload = wire.substr(static_cast<size_t>(at), n);
  return true;
}

// Merges `wire` into `msg` one field at a time: a field the generated parser accepts is parsed
// by it; a string field it refuses (invalid UTF-8) is set through reflection, which does
// not check, and sets `*saw_invalid`; a sub-message it refuses is merged the same way,
// recursively. With `stop_at_invalid`, the fields after the first invalid string are only
// checked for being well-formed, not merged.
bool MergeLenient(std::string_view wire, Message* msg, int depth, bool stop_at_invalid,
                  bool* saw_invalid) {
  if (depth > kMaxDepth || wire.size() > static_cast<size_t>(INT32_MAX)) return false;
  CodedInputStream in(reinterpret_cast<const uint8_t*>(wire.data()), static_cast<int>(wire.size()));
  while (in.CurrentPosition() < static_cast<int>(wire.size())) {
    const int start = in.CurrentPosition();
    const uint32_t tag = in.ReadTag();
    std::string_view payload;
    if (tag == 0 || !SkipValue(in, tag, wire, &payload)) return false;
    const std::string_view field_wire = wire.substr(start, in.CurrentPosition() - start);
    const auto field_in = [&] {
      return CodedInputStream(reinterpret_cast<const uint8_t*>(field_wire.data()),
                              static_cast<int>(field_wire.size()));
    };
    // Each field is parsed into a scratch message first, as a failed parse may leave part of it
    // behind; when that works it is parsed again into `msg`, which keeps protobuf's semantics
    // (a later value replaces an earlier one, zero included; sub-messages merge).
    std::unique_ptr<Message> one(msg->New());
    if (CodedInputStream probe = field_in(); one->MergePartialFromCodedStream(&probe)) {
      if (stop_at_invalid && *saw_invalid) continue;
      CodedInputStream again = field_in();
      if (!msg->MergePartialFromCodedStream(&again)) return false;
      continue;
    }
    const FieldDescriptor* f = msg->GetDescriptor()->FindFieldByNumber(static_cast<int>(tag >> 3));
    if (f == nullptr ||
        WireFormatLite::GetTagWireType(tag) != WireFormatLite::WIRETYPE_LENGTH_DELIMITED) {
      return false;
    }
    // Past the first invalid string (stop_at_invalid), values go to the scratch `one`.
    Message* into = stop_at_invalid && *saw_invalid ? one.get() : msg;
    const Reflection* refl = into->GetReflection();
    if (f->type() == FieldDescriptor::TYPE_STRING) {
      if (f->is_repeated()) {
        refl->AddString(into, f, std::string(payload));
      } else {
        refl->SetString(into, f, std::string(payload));
      }
      *saw_invalid = true;
    } else if (f->type() == FieldDescriptor::TYPE_MESSAGE) {
      Message* sub = f->is_repeated() ? refl->AddMessage(into, f) : refl->MutableMessage(into, f);
      if (!MergeLenient(payload, sub, depth + 1, stop_at_invalid, saw_invalid)) return false;
    } else {
      return false;
    }
  }
  return true;
}

}  // namespace

bool IsValidUtf8(std::string_view s) {
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  const size_t n = s.size();
  size_t i = 0;
  while (i < n) {
    const unsigned char c = p[i];
    if (c < 0x80) {
      ++i;
      continue;
    }
    int len;
    uint32_t cp;
    if (c >= 0xC2 && c <= 0xDF) {
      len = 2, cp = c & 0x1F;
    } else if (c >= 0xE0 && c <= 0xEF) {
      len = 3, cp = c & 0x0F;
    } else if (c >= 0xF0 && c <= 0xF4) {
      len = 4, cp = c & 0x07;
    } else {
      return false;  // a continuation byte, an overlong lead (C0, C1) or beyond U+10FFFF
    }
    if (n - i < static_cast<size_t>(len)) return false;
    for (int k = 1; k < len; ++k) {
      if ((p[i + k] & 0xC0) != 0x80) return false;
      cp = (cp << 6) | (p[i + k] & 0x3F);
    }
    if ((len == 3 && cp < 0x800) || (len == 4 && (cp < 0x10000 || cp > 0x10FFFF)) ||
        (cp >= 0xD800 && cp <= 0xDFFF)) {
      return false;  // overlong, out of range, or a surrogate
    }
    i += len;
  }
  return true;
}

bool ParseKeepingInvalidUtf8(std::string_view wire, Message* msg) {
  msg->Clear();
  bool saw_invalid = false;
  if (!MergeLenient(wire, msg, 0, /*stop_at_invalid=*/false, &saw_invalid)) return false;
  if (!saw_invalid || !InvalidUtf8FieldPath(*msg).empty()) return true;
  // Later values replaced every invalid string (the same field again, or another member of its
  // oneof). The service must still refuse the request: keep the fields up to the first one.
  msg->Clear();
  saw_invalid = false;
  return MergeLenient(wire, msg, 0, /*stop_at_invalid=*/true, &saw_invalid);
}

std::string InvalidUtf8FieldPath(const Message& msg) {
  const Reflection* refl = msg.GetReflection();
  std::vector<const FieldDescriptor*> fields;
  refl->ListFields(msg, &fields);  // set fields, in field-number order
  for (const FieldDescriptor* f : fields) {
    const int count = f->is_repeated() ? refl->FieldSize(msg, f) : 1;
    for (int i = 0; i < count; ++i) {
      if (f->type() == FieldDescriptor::TYPE_STRING) {
        std::string scratch;
        const std::string& v = f->is_repeated()
                                   ? refl->GetRepeatedStringReference(msg, f, i, &scratch)
                                   : refl->GetStringReference(msg, f, &scratch);
        if (!IsValidUtf8(v)) return f->name();
      } else if (f->cpp_type() == FieldDescriptor::CPPTYPE_MESSAGE) {
        const Message& sub =
            f->is_repeated() ? refl->GetRepeatedMessage(msg, f, i) : refl->GetMessage(msg, f);
        if (std::string path = InvalidUtf8FieldPath(sub); !path.empty()) {
          return f->name() + "." + path;
        }
      }
    }
  }
  return "";
}

}  // namespace vla::v1
