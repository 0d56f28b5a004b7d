# vla_engine: model execution (checkpoint loading, tokenizer, backends, the OpenVLA graph).
# Knows nothing of gRPC.
file(GLOB VLA_ENGINE_SRCS CONFIGURE_DEPENDS
  *.cc core/*.cc checkpoint/*.cc tokenizer/*.cc cpu/*.cc openvla/*.cc kv_cache/*.cc)
add_library(vla_engine STATIC ${VLA_ENGINE_SRCS})
vla_sanitizer_optimize(vla_engine)
vla_precompile_headers(vla_engine BASE)
target_include_directories(vla_engine PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(vla_engine
  PUBLIC absl::status absl::statusor absl::strings absl::str_format absl::span absl::time
         absl::flat_hash_map absl::synchronization
  PRIVATE PkgConfig::OPENBLAS nlohmann_json::nlohmann_json ZLIB::ZLIB
          Threads::Threads)
target_compile_options(vla_engine PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-Wall -Wextra -Wno-unused-parameter>)

# The CUDA backend is part of the engine library when a CUDA compiler was found: kernels in
# cuda/*.cu (nvcc, no Abseil), the backend in cuda/*.cc (host compiler). cudart is linked
# statically so binaries need only the driver and cuBLASLt at run time.
if(VLA_HAVE_CUDA)
  file(GLOB VLA_CUDA_SRCS CONFIGURE_DEPENDS cuda/*.cu cuda/*.cc)
  target_sources(vla_engine PRIVATE ${VLA_CUDA_SRCS})
  target_link_libraries(vla_engine PUBLIC CUDA::cudart_static CUDA::cublasLt)
  target_compile_definitions(vla_engine PUBLIC VLA_HAVE_CUDA=1)
  target_compile_options(vla_engine PRIVATE
    $<$<COMPILE_LANGUAGE:CUDA>:${VLA_CUDA_GENCODE} -O3 -lineinfo --expt-relaxed-constexpr>)
endif()
