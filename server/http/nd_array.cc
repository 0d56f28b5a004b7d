#include "server/http/nd_array.h"

#include <cstring>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/strip.h"

namespace vla::server::http {
namespace {

template <typename T>
NdArray TypedArray(const char* dtype, const std::vector<T>& values, std::vector<int64_t> shape) {
  static_assert(sizeof(T) == 4 || sizeof(T) == 8);
  NdArray a{dtype, std::move(shape), std::string(values.size() * sizeof(T), '\0')};
  std::memcpy(a.data.data(), values.data(),
              a.data.size());  // little-endian hosts only (x86, arm64)
  return a;
}

// The item size of a plain numeric dtype descriptor, 0 for anything else.
size_t ItemSize(absl::string_view dtype) {
  if (!dtype.empty() &&
      (dtype[0] == '|' || dtype[0] == '<' || dtype[0] == '>' || dtype[0] == '=')) {
    dtype.remove_prefix(1);
  }
  if (dtype.size() < 2 || absl::string_view("biufc").find(dtype[0]) == absl::string_view::npos) {
    return 0;
  }
  const absl::string_view digits = dtype.substr(1);
  for (const char* size : {"1", "2", "4", "8", "16"}) {
    if (digits == size) return static_cast<size_t>(std::stoi(size));
  }
  return 0;
}

}  // namespace

absl::Status FieldError(absl::string_view field, absl::string_view why) {
  return absl::InvalidArgumentError(absl::StrCat(field, ": ", why));
}

absl::Status CheckByteCount(const NdArray& array, absl::string_view field) {
  const size_t item = ItemSize(array.dtype);
  if (item == 0) {
    return FieldError(field,
                      absl::StrCat("dtype \"", array.dtype, "\" is not a plain numeric dtype"));
  }
  // Items the shape needs, stopping once past what the data could hold (no overflow).
  const size_t have = array.data.size() / item;
  size_t need = 1;
  bool too_many = false;
  for (int64_t d : array.shape) {
    if (d == 0)
      return array.data.empty() ? absl::OkStatus()
                                : FieldError(field, "data given for an empty shape");
    too_many = too_many || static_cast<uint64_t>(d) > have || need > have / static_cast<size_t>(d);
    if (!too_many) need *= static_cast<size_t>(d);
  }
  if (too_many || need * item != array.data.size()) {
    return FieldError(
        field, absl::StrCat(array.data.size(), " data bytes do not match shape [",
                            absl::StrJoin(array.shape, ", "), "] of dtype \"", array.dtype, "\""));
  }
  return absl::OkStatus();
}

absl::StatusOr<openvla::RgbImage> RgbImageFromArray(const NdArray& array, const ImageLimits& limits,
                                                    absl::string_view field) {
  absl::string_view dtype = array.dtype;
  if (!dtype.empty() &&
      (dtype[0] == '|' || dtype[0] == '<' || dtype[0] == '>' || dtype[0] == '=')) {
    dtype.remove_prefix(1);
  }
  if (dtype != "u1") {
    return FieldError(field,
                      absl::StrCat("dtype \"", array.dtype, "\" is not uint8 (\"|u1\"): send the ",
                                   "image as a uint8 [H, W, 3] array"));
  }
  const std::string shape = absl::StrCat("[", absl::StrJoin(array.shape, ", "), "]");
  if (array.shape.size() != 3 || array.shape[2] != 3) {
    return FieldError(field, absl::StrCat("shape ", shape, " is not [H, W, 3] (RGB)"));
  }
  const int64_t h = array.shape[0], w = array.shape[1];
  if (h < 1 || w < 1) return FieldError(field, absl::StrCat("shape ", shape, " has no pixels"));
  if (h > limits.max_side || w > limits.max_side) {
    return FieldError(field, absl::StrCat(w, "x", h, " exceeds the server limit of ",
                                          limits.max_side, " per side"));
  }
  absl::StatusOr<openvla::RgbImage> image =
      RawImage(array.data, static_cast<int>(w), static_cast<int>(h), limits);
  if (!image.ok()) return ImageErrorAt(image.status(), field);
  return image;
}

absl::Status ImageErrorAt(const absl::Status& status, absl::string_view field) {
  return absl::Status(status.code(),
                      absl::StrCat(field, ": ", absl::StripPrefix(status.message(), "image: ")));
}

NdArray Float32Array(const std::vector<float>& values, std::vector<int64_t> shape) {
  return TypedArray("<f4", values, std::move(shape));
}

NdArray Float64Array(const std::vector<double>& values, std::vector<int64_t> shape) {
  return TypedArray("<f8", values, std::move(shape));
}

}  // namespace vla::server::http
