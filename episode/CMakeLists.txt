# vla_episode: the episodes a server holds (sessions by id; Start / Step / End / Expire; the step
# planner, reuse state and session history; replies as plain structs), between the transports
# and the engine. No gRPC, no protobuf, no threads.
file(GLOB VLA_EPISODE_SRCS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(vla_episode STATIC ${VLA_EPISODE_SRCS})
vla_precompile_headers(vla_episode BASE)
target_include_directories(vla_episode PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(vla_episode PUBLIC vla_engine vla_selection absl::status absl::statusor
                      absl::strings)
target_compile_options(vla_episode PRIVATE -Wall -Wextra -Wno-unused-parameter)
