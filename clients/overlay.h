// Pictures of what a step reused (like Figure 3 of the VLA-InfoEntropy paper): the frame the
// model saw with its 16 x 16 grid of 14 x 14-pixel patches, each patch tinted by the role its
// visual token had in the step.
#ifndef VLA_CLIENTS_OVERLAY_H_
#define VLA_CLIENTS_OVERLAY_H_

#include <array>
#include <opencv2/core.hpp>
#include <string>

#include "absl/status/status.h"
#include "vla/v1/policy.pb.h"

namespace vla::clients {

// A visual token's role in one step, from the reply's index lists. Precedence: reused, then
// important, then static.
enum class TokenRole {
  kRecomputed,  // computed in every layer, not static
  kStatic,      // similar to the previous frame, but computed (the layer-adaptive count or the
                // staleness cap left it out of the reuse set)
  kImportant,   // protected from reuse by the important set (entropy / attention ranking)
  kReused,      // not computed in at least one layer: K/V reused from the session cache, or
                // dropped (FastV, SparseVLM)
};

// Tint colour (RGB) and legend name of each role.
cv::Scalar RoleColour(TokenRole role);
const char* RoleName(TokenRole role);

// Roles of the 256 visual tokens (patch index = 16 * row + col) of a Step reply.
std::array<TokenRole, 256> TokenRoles(const vla::v1::StepResponse& step);

// A wire image (encoded PNG/JPEG or raw RGB) as an RGB CV_8UC3 Mat; empty on failure.
cv::Mat ImageToRgb(const vla::v1::Image& image);

// The picture of one step: `rgb` (any size; resized to 224 x 224 as the server does, bicubic)
// scaled up by `scale` (nearest), every patch blended with its role's colour (recomputed
// patches are left as they are), the patch grid drawn, and a legend strip below the image with
// the timestep and each role's count. Size: (224 * scale) wide, (224 * scale + legend) high.
cv::Mat RenderOverlay(const cv::Mat& rgb, const vla::v1::StepResponse& step, int scale = 2);

// The file name of a step's picture: "step_0007.png".
std::string OverlayFileName(uint32_t timestep);

// Renders the step's picture from the frame that was sent and writes DIR/OverlayFileName(t).
// Errors name the file (undecodable frame, encoder or write failure).
absl::Status WriteOverlay(const std::string& dir, const vla::v1::Image& frame,
                          const vla::v1::StepResponse& step);

}  // namespace vla::clients

#endif  // VLA_CLIENTS_OVERLAY_H_
