// Status helpers used everywhere below main: early-return on error, unwrap StatusOr.
#pragma once

#include "absl/status/status.h"
#include "absl/status/statusor.h"

#define VLA_CONCAT_INNER_(a, b) a##b
#define VLA_CONCAT_(a, b) VLA_CONCAT_INNER_(a, b)

// Returns the status from the enclosing function when `expr` is not OK.
#define RETURN_IF_ERROR(expr)                       \
  do {                                              \
    ::absl::Status vla_status_ = (expr);            \
    if (!vla_status_.ok()) return vla_status_;      \
  } while (0)

// `ASSIGN_OR_RETURN(auto x, MakeX());` unwraps a StatusOr or returns its error.
#define ASSIGN_OR_RETURN(lhs, expr) \
  ASSIGN_OR_RETURN_IMPL_(VLA_CONCAT_(vla_statusor_, __LINE__), lhs, expr)
#define ASSIGN_OR_RETURN_IMPL_(tmp, lhs, expr) \
  auto tmp = (expr);                           \
  if (!tmp.ok()) return tmp.status();          \
  lhs = std::move(tmp).value()
