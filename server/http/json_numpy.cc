#include "server/http/json_numpy.h"

#include "absl/strings/escaping.h"
#include "absl/strings/str_cat.h"

namespace vla::server::http {
bool IsJsonNumpy(const nlohmann::json& value) {
  return value.is_object() && value.contains("__numpy__");
}

absl::StatusOr<NdArray> DecodeJsonNumpy(const nlohmann::json& value, absl::string_view field) {
  if (!IsJsonNumpy(value)) {
    return FieldError(
        field, "expected a json-numpy array ({\"__numpy__\": base64, \"dtype\", \"shape\"})");
  }
  const nlohmann::json& data = value["__numpy__"];
  if (!data.is_string()) return FieldError(field, "\"__numpy__\" is not a base64 string");
  if (!value.contains("dtype") || !value["dtype"].is_string()) {
    return FieldError(field, "\"dtype\" is missing or not a string");
  }
  if (!value.contains("shape") || !value["shape"].is_array()) {
    return FieldError(field, "\"shape\" is missing or not a list");
  }
  NdArray out;
  out.dtype = value["dtype"].get<std::string>();
  const nlohmann::json& shape = value["shape"];
  if (shape.size() > kMaxDims)
    return FieldError(field, absl::StrCat("more than ", kMaxDims, " dimensions"));
  for (const nlohmann::json& d : shape) {
    if (!d.is_number_integer() || d.get<int64_t>() < 0) {
      return FieldError(field, "\"shape\" holds something other than non-negative integers");
    }
    out.shape.push_back(d.get<int64_t>());
  }
  if (!absl::Base64Unescape(data.get_ref<const std::string&>(), &out.data)) {
    return FieldError(field, "\"__numpy__\" is not valid base64");
  }
  if (absl::Status s = CheckByteCount(out, field); !s.ok()) return s;
  return out;
}

nlohmann::json EncodeJsonNumpy(const NdArray& array) {
  return nlohmann::json{{"__numpy__", absl::Base64Escape(array.data)},
                        {"dtype", array.dtype},
                        {"shape", array.shape}};
}

}  // namespace vla::server::http
