// msgpack-numpy as openpi's client writes and reads it (openpi_client/msgpack_numpy.py): a numpy
// array is the map
//
//   {b"__ndarray__": True, b"data": <bin: C-order bytes>, b"dtype": "<f4", b"shape": [1, 7]}
//
// whose keys are msgpack bin (Python bytes) and whose dtype is a str (numpy's dtype.str). Every
// other value is plain msgpack. Helpers to read maps whose keys are str or bin, and to write the
// arrays back so that the client's unpackb turns them into numpy arrays.
#pragma once

#include <msgpack.hpp>
#include <optional>
#include <string_view>

#include "absl/status/statusor.h"
#include "server/http/nd_array.h"

namespace vla::server::http {

// Bounds of one unpacked frame, on top of its byte size (which the transport caps).
struct MsgpackLimits {
  size_t max_map_entries = 1024;
  size_t max_array_entries = 4096;
  size_t max_depth = 32;
};

// The one msgpack object of `frame`, or INVALID_ARGUMENT "frame: not msgpack (...)" when the
// bytes are not a single well-formed object within `limits` (trailing bytes, truncation, an ext
// type, too deep or too many entries).
absl::StatusOr<msgpack::object_handle> UnpackFrame(absl::string_view frame,
                                                   const MsgpackLimits& limits = {});

// The bytes of a str or bin object; nullopt for any other type.
std::optional<absl::string_view> AsBytes(const msgpack::object& o);
// The value of `key` in map `map` (keys compared as bytes, str or bin alike); nullptr when the
// map has no such key or `map` is not a map.
const msgpack::object* FindKey(const msgpack::object& map, absl::string_view key);
// msgpack's type name of `o`, for messages: "map", "str", "bin", "int", ...
const char* TypeName(const msgpack::object& o);

// Whether `o` is a map with the "__ndarray__" key (what the client's unpack_array decodes).
bool IsMsgpackNdArray(const msgpack::object& o);
// The array `o` encodes, or INVALID_ARGUMENT "FIELD: ..." (data not bin, dtype not a string,
// shape not a list of non-negative integers, byte count not matching dtype and shape).
absl::StatusOr<NdArray> DecodeMsgpackNdArray(const msgpack::object& o, absl::string_view field);

using Packer = msgpack::packer<msgpack::sbuffer>;
// Writes `array` as the client's pack_array does.
void PackNdArray(Packer& pk, const NdArray& array);
// Writes `s` as a msgpack str.
void PackStr(Packer& pk, absl::string_view s);
// Writes `v` as a msgpack float64 into `buf`, the buffer of the packer in use. (Packer's own
// pack_double writes an integral value as an integer, so that 3.0 would reach Python as int 3.)
void PackFloat64(msgpack::sbuffer& buf, double v);

}  // namespace vla::server::http
