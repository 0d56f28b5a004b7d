// json-numpy's encoding of a numpy array (the PyPI package json-numpy, which OpenVLA's
// vla-scripts/deploy.py and its clients patch into `json`):
//
//   {"__numpy__": "<base64 of the C-order bytes>", "dtype": "<f8", "shape": [7]}
//
// "dtype" is numpy's descriptor string (numpy.lib.format.dtype_to_descr of a plain dtype).
#pragma once

#include <string_view>

#include "absl/status/statusor.h"
#include "nlohmann/json.hpp"
#include "server/http/nd_array.h"

namespace vla::server::http {

// Whether `value` is an object with the "__numpy__" key (what json-numpy's object_hook decodes).
bool IsJsonNumpy(const nlohmann::json& value);

// The array `value` encodes, or INVALID_ARGUMENT "FIELD: ..." when it is not a json-numpy array:
// "__numpy__" not base64, "dtype" not a string, "shape" not a list of non-negative integers (at
// most 32 of them), or a byte count that does not match dtype and shape (plain numeric dtypes:
// b/i/u/f/c kinds of 1, 2, 4, 8 or 16 bytes).
absl::StatusOr<NdArray> DecodeJsonNumpy(const nlohmann::json& value, absl::string_view field);

// The json-numpy object of `array`.
nlohmann::json EncodeJsonNumpy(const NdArray& array);

}  // namespace vla::server::http
