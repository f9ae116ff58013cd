# A project that uses the installed client, as a robot stack would:
#   cmake -S clients/cpp/tests/consumer -B <dir> -DCMAKE_PREFIX_PATH=<the install prefix>
cmake_minimum_required(VERSION 3.16)
project(nerfgrad_consumer CXX)
find_package(nerfgrad_client 0.1 CONFIG REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE nerfgrad_client::nerfgrad_client)
