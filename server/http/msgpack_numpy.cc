#include "server/http/msgpack_numpy.h"

#include <cstring>
#include <exception>

#include "absl/strings/str_cat.h"

namespace vla::server::http {
namespace {

void PackBin(Packer& pk, absl::string_view b) {
  pk.pack_bin(static_cast<uint32_t>(b.size()));
  pk.pack_bin_body(b.data(), static_cast<uint32_t>(b.size()));
}

}  // namespace

absl::StatusOr<msgpack::object_handle> UnpackFrame(absl::string_view frame,
                                                   const MsgpackLimits& limits) {
  const size_t bytes = frame.size();
  // str/bin/ext sizes are bounded by the frame itself; ext types are refused (size 0).
  const msgpack::unpack_limit limit(limits.max_array_entries, limits.max_map_entries, bytes, bytes,
                                    0, limits.max_depth);
  size_t offset = 0;
  msgpack::object_handle handle;
  try {
    handle = msgpack::unpack(frame.data(), bytes, offset, nullptr, nullptr, limit);
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("frame: not msgpack (", e.what(), ")"));
  }
  if (offset != bytes) {
    return absl::InvalidArgumentError(
        absl::StrCat("frame: not msgpack (", bytes - offset, " bytes follow the first object)"));
  }
  return handle;
}

std::optional<absl::string_view> AsBytes(const msgpack::object& o) {
  if (o.type == msgpack::type::STR) return absl::string_view(o.via.str.ptr, o.via.str.size);
  if (o.type == msgpack::type::BIN) return absl::string_view(o.via.bin.ptr, o.via.bin.size);
  return std::nullopt;
}

const msgpack::object* FindKey(const msgpack::object& map, absl::string_view key) {
  if (map.type != msgpack::type::MAP) return nullptr;
  for (uint32_t i = 0; i < map.via.map.size; ++i) {
    const msgpack::object_kv& kv = map.via.map.ptr[i];
    if (AsBytes(kv.key) == key) return &kv.val;
  }
  return nullptr;
}

const char* TypeName(const msgpack::object& o) {
  using T = msgpack::type::object_type;
  static constexpr std::pair<T, const char*> kNames[] = {
      {T::NIL, "nil"},
      {T::BOOLEAN, "bool"},
      {T::POSITIVE_INTEGER, "int"},
      {T::NEGATIVE_INTEGER, "int"},
      {T::FLOAT32, "float"},
      {T::FLOAT64, "float"},
      {T::STR, "str"},
      {T::BIN, "bin"},
      {T::ARRAY, "array"},
      {T::MAP, "map"},
      {T::EXT, "ext"},
  };
  for (const auto& [type, name] : kNames) {
    if (type == o.type) return name;
  }
  return "unknown";
}

bool IsMsgpackNdArray(const msgpack::object& o) { return FindKey(o, "__ndarray__") != nullptr; }

absl::StatusOr<NdArray> DecodeMsgpackNdArray(const msgpack::object& o, absl::string_view field) {
  if (!IsMsgpackNdArray(o)) {
    return FieldError(
        field, "expected a msgpack-numpy array (a map with __ndarray__, data, dtype, shape)");
  }
  const msgpack::object* data = FindKey(o, "data");
  const msgpack::object* dtype = FindKey(o, "dtype");
  const msgpack::object* shape = FindKey(o, "shape");
  if (data == nullptr || data->type != msgpack::type::BIN) {
    return FieldError(field, "the array's \"data\" is missing or not bytes");
  }
  if (dtype == nullptr || !AsBytes(*dtype)) {
    return FieldError(field, "the array's \"dtype\" is missing or not a string");
  }
  if (shape == nullptr || shape->type != msgpack::type::ARRAY) {
    return FieldError(field, "the array's \"shape\" is missing or not a list");
  }
  if (shape->via.array.size > kMaxDims) {
    return FieldError(field, absl::StrCat("more than ", kMaxDims, " dimensions"));
  }
  NdArray out;
  out.dtype = std::string(*AsBytes(*dtype));
  for (uint32_t i = 0; i < shape->via.array.size; ++i) {
    const msgpack::object& d = shape->via.array.ptr[i];
    if (d.type != msgpack::type::POSITIVE_INTEGER || d.via.u64 > INT64_MAX) {
      return FieldError(field,
                        "the array's \"shape\" holds something other than non-negative integers");
    }
    out.shape.push_back(static_cast<int64_t>(d.via.u64));
  }
  out.data.assign(data->via.bin.ptr, data->via.bin.size);
  if (absl::Status s = CheckByteCount(out, field); !s.ok()) return s;
  return out;
}

void PackStr(Packer& pk, absl::string_view s) {
  pk.pack_str(static_cast<uint32_t>(s.size()));
  pk.pack_str_body(s.data(), static_cast<uint32_t>(s.size()));
}

void PackFloat64(msgpack::sbuffer& buf, double v) {
  uint64_t bits;
  std::memcpy(&bits, &v, sizeof(bits));
  char out[9] = {static_cast<char>(0xcb)};
  for (int i = 0; i < 8; ++i) out[1 + i] = static_cast<char>(bits >> (56 - 8 * i));
  buf.write(out, sizeof(out));
}

void PackNdArray(Packer& pk, const NdArray& array) {
  pk.pack_map(4);
  PackBin(pk, "__ndarray__");
  pk.pack_true();
  PackBin(pk, "data");
  PackBin(pk, array.data);
  PackBin(pk, "dtype");
  PackStr(pk, array.dtype);
  PackBin(pk, "shape");
  pk.pack_array(static_cast<uint32_t>(array.shape.size()));
  for (int64_t d : array.shape) pk.pack_int64(d);
}

}  // namespace vla::server::http
