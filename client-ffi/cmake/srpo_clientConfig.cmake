# CMake package of the srpo-client C library (installed by scripts/install-c-client.sh):
#   find_package(srpo_client REQUIRED)
#   target_link_libraries(app PRIVATE srpo_client::srpo_client)          # libsrpo_client.so
#   target_link_libraries(app PRIVATE srpo_client::srpo_client_static)   # libsrpo_client.a
# Headers: srpo_client.h (C), srpo_client.hpp (C++17).
include(CMakeFindDependencyMacro)
find_dependency(Threads)

get_filename_component(_srpo_prefix "${CMAKE_CURRENT_LIST_DIR}/../../.." ABSOLUTE)

if(NOT TARGET srpo_client::srpo_client)
  add_library(srpo_client::srpo_client SHARED IMPORTED)
  set_target_properties(srpo_client::srpo_client PROPERTIES
    IMPORTED_LOCATION "${_srpo_prefix}/lib/libsrpo_client.so"
    INTERFACE_INCLUDE_DIRECTORIES "${_srpo_prefix}/include")
endif()

if(NOT TARGET srpo_client::srpo_client_static)
  add_library(srpo_client::srpo_client_static STATIC IMPORTED)
  # what the Rust standard library needs from the system (rustc --print native-static-libs)
  set_target_properties(srpo_client::srpo_client_static PROPERTIES
    IMPORTED_LOCATION "${_srpo_prefix}/lib/libsrpo_client.a"
    INTERFACE_INCLUDE_DIRECTORIES "${_srpo_prefix}/include"
    INTERFACE_LINK_LIBRARIES "Threads::Threads;gcc_s;util;rt;m;dl")
endif()

unset(_srpo_prefix)
