# vla_selection: pure token-selection math and policies (VLA-InfoEntropy, VLA-Cache, FastV,
# SparseVLM). Plain arrays in, plain structs out; no engine, backend or gRPC types.
file(GLOB VLA_SELECTION_SRCS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(vla_selection STATIC ${VLA_SELECTION_SRCS})
vla_sanitizer_optimize(vla_selection)
target_compile_features(vla_selection PUBLIC cxx_std_20)
target_include_directories(vla_selection PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(vla_selection PUBLIC absl::status absl::statusor absl::strings)
target_compile_options(vla_selection PRIVATE -Wall -Wextra -Wswitch-enum)
