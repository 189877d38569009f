cmake_minimum_required(VERSION 3.18...3.30)
project(pointsss LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
  OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)
find_package(Threads REQUIRED)
# Embree 3 (Debian's libembree-dev): the ray scene (src/core/ray_scene.cpp)
find_package(embree 3.13 REQUIRED)

# --- numerical core: one private extension module, pointsss._core -------------
file(GLOB POINTSSS_CORE_SOURCES CONFIGURE_DEPENDS src/core/*.cpp)
file(GLOB POINTSSS_BIND_SOURCES CONFIGURE_DEPENDS src/bindings/*.cpp)
# NOSTRIP keeps symbols so that perf can say where the time goes (docs/performance.md)
nanobind_add_module(_core NB_STATIC NOSTRIP ${POINTSSS_CORE_SOURCES} ${POINTSSS_BIND_SOURCES})
target_include_directories(_core PRIVATE include)
target_link_libraries(_core PRIVATE Threads::Threads embree)
target_compile_options(_core PRIVATE -O3 -Wall -Wextra)
install(TARGETS _core LIBRARY DESTINATION pointsss)

nanobind_add_stub(_core_stub
  MODULE _core
  OUTPUT _core.pyi
  PYTHON_PATH $<TARGET_FILE_DIR:_core>
  DEPENDS _core)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/_core.pyi DESTINATION pointsss)

# --- gRPC contracts: generated at build time, never committed -----------------
file(GLOB POINTSSS_PROTOS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/proto/pointsss/rpc/v1/*.proto)
if(POINTSSS_PROTOS)
  set(PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR}/proto_gen)
  set(PROTO_GENERATED)
  foreach(proto ${POINTSSS_PROTOS})
    get_filename_component(stem ${proto} NAME_WE)
    list(APPEND PROTO_GENERATED
      ${PROTO_OUT}/pointsss/rpc/v1/${stem}_pb2.py
      ${PROTO_OUT}/pointsss/rpc/v1/${stem}_pb2.pyi
      ${PROTO_OUT}/pointsss/rpc/v1/${stem}_pb2_grpc.py)
  endforeach()
  add_custom_command(
    OUTPUT ${PROTO_GENERATED}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${PROTO_OUT}
    COMMAND "${Python_EXECUTABLE}" -m grpc_tools.protoc
            -I ${CMAKE_CURRENT_SOURCE_DIR}/proto
            --python_out=${PROTO_OUT} --pyi_out=${PROTO_OUT} --grpc_python_out=${PROTO_OUT}
            ${POINTSSS_PROTOS}
    DEPENDS ${POINTSSS_PROTOS}
    COMMENT "Generating gRPC code from proto/")
  add_custom_target(pointsss_protos ALL DEPENDS ${PROTO_GENERATED})
  install(FILES ${PROTO_GENERATED} DESTINATION pointsss/rpc/v1)
endif()
