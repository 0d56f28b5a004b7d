// An n-dimensional array as numpy's wire codecs carry it (json-numpy for OpenVLA's REST /act,
// msgpack-numpy for openpi's WebSocket protocol), and the one conversion the server needs: a
// uint8 [H, W, 3] array to an RGB image.
#pragma once

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/openvla/preprocess.h"
#include "server/image_decoder.h"

namespace vla::server::http {

struct NdArray {
  std::string dtype;           // numpy's descriptor string: "|u1", "<f4", "<f8", ...
  std::vector<int64_t> shape;  // empty: a scalar
  std::string data;            // the C-order bytes, product(shape) * itemsize of them
};

// INVALID_ARGUMENT "FIELD: WHY": every validation error of server/http names its field first.
absl::Status FieldError(absl::string_view field, absl::string_view why);

// Most dimensions a decoded array may have (numpy's own limit is 64).
inline constexpr size_t kMaxDims = 32;

// OK when `array.data` holds exactly product(shape) items of its dtype, a plain numeric one
// ([|<>=] then kind b, i, u, f or c and an item size of 1, 2, 4, 8 or 16 bytes); else
// INVALID_ARGUMENT "FIELD: ...".
absl::Status CheckByteCount(const NdArray& array, absl::string_view field);

// The RGB image held by `array`, at its own size: dtype uint8 ("|u1", also spelled "u1", "<u1",
// ">u1", "=u1"), shape [H, W, 3] with H, W >= 1 within `limits`, exactly H * W * 3 bytes. Else
// INVALID_ARGUMENT "FIELD: ..." saying what was wrong.
absl::StatusOr<openvla::RgbImage> RgbImageFromArray(const NdArray& array, const ImageLimits& limits,
                                                    absl::string_view field);

// An error of server/image_decoder.h ("image: ...") said of `field` instead ("FIELD: ...").
absl::Status ImageErrorAt(const absl::Status& status, absl::string_view field);

// A float32 array ("<f4") of `shape` holding `values`, or float64 ("<f8") for the double overload.
NdArray Float32Array(const std::vector<float>& values, std::vector<int64_t> shape);
NdArray Float64Array(const std::vector<double>& values, std::vector<int64_t> shape);

}  // namespace vla::server::http
