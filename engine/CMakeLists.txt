# vla_engine: model execution (checkpoint loading, tokenizer, backends, the OpenVLA graph).
# Knows nothing of gRPC.
file(GLOB VLA_ENGINE_SRCS CONFIGURE_DEPENDS
  *.cc core/*.cc checkpoint/*.cc tokenizer/*.cc cpu/*.cc openvla/*.cc kv_cache/*.cc)
add_library(vla_engine STATIC ${VLA_ENGINE_SRCS})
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

# Tools: each engine/tools/<name>.cc with a main() becomes build/bin/vla-<name> (underscores
# become dashes), linked against the engine.
file(GLOB VLA_TOOL_SRCS CONFIGURE_DEPENDS tools/*.cc)
file(GLOB VLA_TOOL_LIB_SRCS CONFIGURE_DEPENDS tools/lib/*.cc)
if(VLA_TOOL_LIB_SRCS)
  add_library(vla_tools_lib STATIC ${VLA_TOOL_LIB_SRCS})
  target_include_directories(vla_tools_lib PUBLIC ${CMAKE_SOURCE_DIR})
  target_link_libraries(vla_tools_lib PUBLIC vla_engine absl::flags absl::flags_parse
                        PRIVATE PkgConfig::SENTENCEPIECE nlohmann_json::nlohmann_json)
endif()
# libsentencepiece comes first on every link line that has it (see VLA_SENTENCEPIECE_FIRST in
# cmake/VlaDependencies.cmake).
foreach(src ${VLA_TOOL_SRCS})
  get_filename_component(stem ${src} NAME_WE)
  string(REPLACE "_" "-" exe "vla-${stem}")
  add_executable(${exe} ${src})
  target_link_libraries(${exe} PRIVATE PkgConfig::SENTENCEPIECE vla_engine vla_selection
                        absl::flags absl::flags_parse nlohmann_json::nlohmann_json)
  target_compile_definitions(${exe} PRIVATE VLA_TOOLS_HAVE_SELECTION=1)
  if(TARGET vla_tools_lib)
    target_link_libraries(${exe} PRIVATE vla_tools_lib)
  endif()
endforeach()

# The embedded default model, generated at build time by vla-make-tiny-model (fixed seed).
if(TARGET vla-make-tiny-model)
  add_custom_command(
    OUTPUT ${VLA_DEFAULT_MODEL_DIR}/config.json
    COMMAND vla-make-tiny-model --out ${VLA_DEFAULT_MODEL_DIR} --seed 0
    DEPENDS vla-make-tiny-model
    COMMENT "Generating the embedded tiny OpenVLA checkpoint")
  add_custom_target(vla_tiny_model ALL DEPENDS ${VLA_DEFAULT_MODEL_DIR}/config.json)
else()
  add_custom_target(vla_tiny_model)
endif()
