# The C++ controller example, linked against the installed srpo_client package:
#   cmake -S examples/cpp-controller -B build -DCMAKE_PREFIX_PATH=<prefix of install-c-client.sh>
cmake_minimum_required(VERSION 3.16)
project(srpo_cpp_controller LANGUAGES CXX)

find_package(srpo_client 0.1 REQUIRED CONFIG)

add_executable(cpp-controller main.cpp)
target_compile_features(cpp-controller PRIVATE cxx_std_17)
target_compile_options(cpp-controller PRIVATE -Wall -Wextra -Werror)
# static: the binary runs without LD_LIBRARY_PATH; srpo_client::srpo_client is the shared one
target_link_libraries(cpp-controller PRIVATE srpo_client::srpo_client_static)
