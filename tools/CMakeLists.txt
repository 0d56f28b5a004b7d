# Tools: each tools/<name>.cc with a main() becomes build/bin/vla-<name> (underscores become
# dashes). Clients of the engine, selection and episode libraries: none of them depends on the
# tools.
file(GLOB VLA_TOOL_SRCS CONFIGURE_DEPENDS *.cc)
file(GLOB VLA_TOOL_LIB_SRCS CONFIGURE_DEPENDS lib/*.cc)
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
  target_link_libraries(${exe} PRIVATE PkgConfig::SENTENCEPIECE vla_episode vla_engine
                        vla_selection absl::flags absl::flags_parse nlohmann_json::nlohmann_json)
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
