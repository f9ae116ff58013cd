# nerfgrad C++ client: a library (nerfgrad_client::nerfgrad_client), its example and its tests.
#
#   cmake -S clients/cpp -B clients/cpp/build -DCMAKE_BUILD_TYPE=Release
#   cmake --build clients/cpp/build -j2
#   cmake --install clients/cpp/build --prefix <prefix>
#
# Needs gRPC C++ and protobuf (Debian: libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev) and,
# for the tests, GoogleTest (libgtest-dev). The stubs are generated at build time from the
# repository's one contract, proto/nerfgrad/v1/geometry.proto (NERFGRAD_PROTO_DIR).
cmake_minimum_required(VERSION 3.16)
project(nerfgrad_client VERSION 0.2.0 LANGUAGES CXX)

option(NERFGRAD_CLIENT_BUILD_EXAMPLES "Build clients/cpp/examples" ON)
option(NERFGRAD_CLIENT_BUILD_TESTS "Build the GoogleTest suite (needs GTest)" ON)
option(NERFGRAD_CLIENT_BUILD_BENCH "Build the timing loops bench/cpp_client.py drives" OFF)
option(BUILD_SHARED_LIBS "Build libnerfgrad_client as a shared library" ON)
set(NERFGRAD_PROTO_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../proto" CACHE PATH
    "The folder holding nerfgrad/v1/geometry.proto")

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_CXX_STANDARD 17 CACHE STRING "C++ standard (17 or 20)")
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
# Installed programs find the installed libnerfgrad_client beside them (<prefix>/lib...).
if(NOT DEFINED CMAKE_INSTALL_RPATH)
  set(CMAKE_INSTALL_RPATH "$ORIGIN/../${CMAKE_INSTALL_LIBDIR}")
endif()

find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_program(NERFGRAD_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
if(NOT Protobuf_PROTOC_EXECUTABLE)
  find_program(Protobuf_PROTOC_EXECUTABLE protoc REQUIRED)
endif()

# --- the stubs, generated from the one .proto ------------------------------------------------------
set(_proto "${NERFGRAD_PROTO_DIR}/nerfgrad/v1/geometry.proto")
if(NOT EXISTS "${_proto}")
  message(FATAL_ERROR "geometry.proto not found under NERFGRAD_PROTO_DIR=${NERFGRAD_PROTO_DIR}")
endif()
set(_gen "${CMAKE_CURRENT_BINARY_DIR}/generated")
set(_gen_srcs "${_gen}/nerfgrad/v1/geometry.pb.cc" "${_gen}/nerfgrad/v1/geometry.grpc.pb.cc")
set(_gen_hdrs "${_gen}/nerfgrad/v1/geometry.pb.h" "${_gen}/nerfgrad/v1/geometry.grpc.pb.h")
add_custom_command(
  OUTPUT ${_gen_srcs} ${_gen_hdrs}
  COMMAND ${CMAKE_COMMAND} -E make_directory "${_gen}"
  COMMAND ${Protobuf_PROTOC_EXECUTABLE} -I "${NERFGRAD_PROTO_DIR}" --cpp_out "${_gen}" --grpc_out "${_gen}"
          "--plugin=protoc-gen-grpc=${NERFGRAD_GRPC_CPP_PLUGIN}" "${_proto}"
  DEPENDS "${_proto}"
  COMMENT "protoc: nerfgrad/v1/geometry.proto -> C++ and gRPC C++ stubs"
  VERBATIM)

# --- the library -------------------------------------------------------------------------------------
add_library(nerfgrad_client src/client.cpp ${_gen_srcs})
add_library(nerfgrad_client::nerfgrad_client ALIAS nerfgrad_client)
target_compile_features(nerfgrad_client PUBLIC cxx_std_17)
target_include_directories(nerfgrad_client
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE "${_gen}")
# Private: the public header includes neither gRPC nor protobuf. A static build still exports them
# as link-only dependencies, which the package config then finds (find_dependency).
target_link_libraries(nerfgrad_client PRIVATE gRPC::grpc++ protobuf::libprotobuf)
# The SONAME changes whenever the ABI may: with the major version from 1.0 on, and before that
# with the minor too, since every 0.x release may break it (0.2.0 renamed Box to BoxAnswer and
# grew the obstacle overloads), so a program linked against 0.1 is refused by 0.2's loader rather
# than crashing in it: libnerfgrad_client.so.0.2
if(PROJECT_VERSION_MAJOR EQUAL 0)
  set(_soversion ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
else()
  set(_soversion ${PROJECT_VERSION_MAJOR})
endif()
set_target_properties(nerfgrad_client PROPERTIES
  VERSION ${PROJECT_VERSION} SOVERSION ${_soversion}
  CXX_VISIBILITY_PRESET default EXPORT_NAME nerfgrad_client)

# --- install and the CMake package ----------------------------------------------------------------------
install(TARGETS nerfgrad_client EXPORT nerfgrad_clientTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(DIRECTORY include/nerfgrad DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
set(_cmake_dir "${CMAKE_INSTALL_LIBDIR}/cmake/nerfgrad_client")
install(EXPORT nerfgrad_clientTargets NAMESPACE nerfgrad_client:: DESTINATION "${_cmake_dir}")
set(NERFGRAD_CLIENT_STATIC OFF)
if(NOT BUILD_SHARED_LIBS)
  set(NERFGRAD_CLIENT_STATIC ON)
endif()
configure_package_config_file(cmake/nerfgrad_clientConfig.cmake.in
  "${CMAKE_CURRENT_BINARY_DIR}/nerfgrad_clientConfig.cmake" INSTALL_DESTINATION "${_cmake_dir}")
write_basic_package_version_file("${CMAKE_CURRENT_BINARY_DIR}/nerfgrad_clientConfigVersion.cmake"
  COMPATIBILITY SameMajorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/nerfgrad_clientConfig.cmake"
              "${CMAKE_CURRENT_BINARY_DIR}/nerfgrad_clientConfigVersion.cmake" DESTINATION "${_cmake_dir}")

# --- example and tests ----------------------------------------------------------------------------------
if(NERFGRAD_CLIENT_BUILD_EXAMPLES)
  add_executable(point_robot examples/point_robot.cpp)
  target_link_libraries(point_robot PRIVATE nerfgrad_client::nerfgrad_client)
  set_target_properties(point_robot PROPERTIES OUTPUT_NAME nerfgrad-point-robot)
  install(TARGETS point_robot RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
endif()

if(NERFGRAD_CLIENT_BUILD_TESTS)
  find_package(GTest REQUIRED)
  add_executable(nerfgrad_client_test tests/client_test.cpp)
  target_link_libraries(nerfgrad_client_test PRIVATE nerfgrad_client::nerfgrad_client GTest::gtest GTest::gtest_main)
endif()

if(NERFGRAD_CLIENT_BUILD_BENCH)
  add_executable(nerfgrad_client_bench bench/client_bench.cpp)
  target_link_libraries(nerfgrad_client_bench PRIVATE nerfgrad_client::nerfgrad_client)
endif()
