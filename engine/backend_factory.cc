#include <cstdlib>
#include <string>

#include "absl/strings/cord.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "engine/backend.h"

namespace vla {

namespace {
constexpr absl::string_view kDeviceLostPayload = "type.googleapis.com/vla.DeviceLost";
}  // namespace

absl::Status DeviceLostError(absl::string_view message) {
  absl::Status s = absl::UnavailableError(absl::StrCat("device lost: ", message));
  s.SetPayload(kDeviceLostPayload, absl::Cord("1"));
  return s;
}

bool IsDeviceLost(const absl::Status& status) {
  return status.GetPayload(kDeviceLostPayload).has_value();
}

absl::StatusOr<std::unique_ptr<Backend>> MakeBackendFromSpec(const std::string& spec) {
  if (spec == "cpu") return MakeCpuBackend();
  if (spec == "auto") {
    if (CudaDeviceCount() > 0) return MakeCudaBackend(0);
    return MakeCpuBackend();
  }
  if (spec == "cuda") return MakeCudaBackend(0);
  if (spec.rfind("cuda:", 0) == 0) {
    int index = -1;
    if (!absl::SimpleAtoi(spec.substr(5), &index) || index < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("device \"", spec, "\": expected cuda:N with N a device index"));
    }
    return MakeCudaBackend(index);
  }
  return absl::InvalidArgumentError(
      absl::StrCat("device \"", spec, "\": expected auto, cpu, cuda or cuda:N"));
}

}  // namespace vla
