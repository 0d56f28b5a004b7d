# vla_proto: the generated protobuf + gRPC code of proto/vla/v1/*.proto and of the standard
# grpc.health.v1 protocol (for vla-health-probe). Code includes "vla/v1/policy.pb.h",
# "vla/v1/policy.grpc.pb.h" and "grpc/health/v1/health.grpc.pb.h".
set(VLA_PROTO_FILES vla/v1/policy.proto grpc/health/v1/health.proto)
set(VLA_PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR})

if(TARGET protobuf::protoc)
  set(VLA_PROTOC $<TARGET_FILE:protobuf::protoc>)
else()
  set(VLA_PROTOC ${Protobuf_PROTOC_EXECUTABLE})
endif()

set(VLA_PROTO_SRCS)
set(VLA_PROTO_HDRS)
foreach(proto ${VLA_PROTO_FILES})
  get_filename_component(dir ${proto} DIRECTORY)
  get_filename_component(stem ${proto} NAME_WE)
  set(base ${VLA_PROTO_OUT}/${dir}/${stem})
  set(outs ${base}.pb.cc ${base}.pb.h ${base}.grpc.pb.cc ${base}.grpc.pb.h)
  set(grpc_opts "")
  if(proto MATCHES "^vla/")  # the service's request parsing: vla/v1/request_parsing.h
    set(grpc_opts "additional_header_includes=vla/v1/request_parsing.h:")
  endif()
  add_custom_command(
    OUTPUT ${outs}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${VLA_PROTO_OUT}
    COMMAND ${VLA_PROTOC}
      -I ${CMAKE_CURRENT_SOURCE_DIR}
      --cpp_out=${VLA_PROTO_OUT}
      --grpc_out=${grpc_opts}${VLA_PROTO_OUT}
      --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN}
      ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    COMMENT "protoc ${proto}"
    VERBATIM)
  list(APPEND VLA_PROTO_SRCS ${base}.pb.cc ${base}.grpc.pb.cc)
  list(APPEND VLA_PROTO_HDRS ${base}.pb.h ${base}.grpc.pb.h)
endforeach()

# vla/v1/request_parsing.h: the server's request parsing (why: that header); the generated
# policy.grpc.pb.h includes it (grpc_opts above).
add_library(vla_proto STATIC ${VLA_PROTO_SRCS} ${VLA_PROTO_HDRS} vla/v1/request_parsing.cc)
vla_sanitizer_optimize(vla_proto)
target_include_directories(vla_proto PUBLIC ${VLA_PROTO_OUT} ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(vla_proto PUBLIC protobuf::libprotobuf PkgConfig::GRPCPP)
# Generated code is not ours to lint.
set_target_properties(vla_proto PROPERTIES CXX_CLANG_TIDY "")
