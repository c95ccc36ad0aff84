# libcsm: csm tables in process (C, C++17), on the same kernel as the Python extension (../kernel/).
#   cmake -S client/native -B build && cmake --build build && ctest --test-dir build
#   cmake --install build --prefix P
cmake_minimum_required(VERSION 3.16)
project(csm VERSION 0.3.0 LANGUAGES C CXX)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
include(GNUInstallDirs)

set(CSM_KERNEL_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../kernel)
# The ABI's version in the SONAMEs (libcsm.so.0.3, libcsm_client.so.0.3): while the major version is 0, a minor
# release may change the C ABI, as csmConfigVersion's SameMinorVersion says.
if(PROJECT_VERSION_MAJOR EQUAL 0)
  set(CSM_SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
else()
  set(CSM_SOVERSION ${PROJECT_VERSION_MAJOR})
endif()
# Release builds install stripped libraries (the symbols a program links against stay, in the dynamic table).
set(CSM_STRIP $<OR:$<CONFIG:Release>,$<CONFIG:MinSizeRel>>)
option(CSM_BUILD_TESTS "Build the tests" ON)
option(CSM_BUILD_EXAMPLES "Build the examples" ON)

# The Python extension's flags: the same arithmetic, so the same bits (no contraction into FMA).
set(CSM_KERNEL_FLAGS -O3 -ffp-contract=off)

add_library(csm SHARED src/table.c src/generated.c ${CSM_KERNEL_DIR}/csm_kernel.c ${CSM_KERNEL_DIR}/csm_plan.c)
add_library(csm::csm ALIAS csm)
target_include_directories(csm
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE ${CSM_KERNEL_DIR})
target_compile_options(csm PRIVATE ${CSM_KERNEL_FLAGS} -Wall -Wextra)
target_link_libraries(csm PRIVATE m ${CMAKE_DL_LIBS})
set_target_properties(csm PROPERTIES VERSION ${PROJECT_VERSION} SOVERSION ${CSM_SOVERSION}
  C_VISIBILITY_PRESET default)
target_link_options(csm PRIVATE $<${CSM_STRIP}:-s>)

install(TARGETS csm EXPORT csmTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES include/csm.h include/csm.hpp DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(EXPORT csmTargets NAMESPACE csm:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/csm)
include(CMakePackageConfigHelpers)
configure_package_config_file(cmake/csmConfig.cmake.in ${CMAKE_CURRENT_BINARY_DIR}/csmConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/csm)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/csmConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/csmConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/csmConfigVersion.cmake
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/csm)
configure_file(cmake/csm.pc.in ${CMAKE_CURRENT_BINARY_DIR}/csm.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/csm.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

# The Zenoh client, csm_client_* of csm.h: a Rust library on the zenoh crates, built by cargo.
find_program(CARGO cargo)
if(CARGO)
  set(CSM_WITH_CLIENT_DEFAULT ON)
else()
  set(CSM_WITH_CLIENT_DEFAULT OFF)
endif()
option(CSM_WITH_CLIENT "Build the Zenoh client (needs cargo)" ${CSM_WITH_CLIENT_DEFAULT})
if(CSM_WITH_CLIENT)
  if(NOT CARGO)
    message(FATAL_ERROR "CSM_WITH_CLIENT needs cargo")
  endif()
  set(CSM_CARGO_DIR ${CMAKE_CURRENT_BINARY_DIR}/cargo CACHE PATH "cargo's target directory for the client")
  file(STRINGS ${CMAKE_CURRENT_SOURCE_DIR}/rust/Cargo.toml _cargo_version REGEX "^version = " LIMIT_COUNT 1)
  if(NOT _cargo_version STREQUAL "version = \"${PROJECT_VERSION}\"")
    message(FATAL_ERROR "rust/Cargo.toml has ${_cargo_version}, expected ${PROJECT_VERSION} (the SONAME's version)")
  endif()
  # cargo's library (its SONAME from rust/build.rs), copied beside libcsm as libcsm.so is: the versioned file,
  # stripped in Release (17 MB to 13), and the SONAME's and the linker's names as links to it.
  set(CSM_CLIENT_SONAME libcsm_client.so.${CSM_SOVERSION})
  set(CSM_CLIENT_SO ${CMAKE_CURRENT_BINARY_DIR}/libcsm_client.so.${PROJECT_VERSION})
  file(GLOB CSM_CLIENT_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/rust/src/*.rs)
  add_custom_command(OUTPUT ${CSM_CLIENT_SO}
    COMMAND ${CMAKE_COMMAND} -E env CARGO_TARGET_DIR=${CSM_CARGO_DIR}
            ${CARGO} build --release --locked --manifest-path ${CMAKE_CURRENT_SOURCE_DIR}/rust/Cargo.toml
    COMMAND ${CMAKE_COMMAND} -E copy ${CSM_CARGO_DIR}/release/libcsm_client.so ${CSM_CLIENT_SO}
    COMMAND "$<IF:$<AND:${CSM_STRIP},$<BOOL:${CMAKE_STRIP}>>,${CMAKE_STRIP};--strip-unneeded;${CSM_CLIENT_SO},${CMAKE_COMMAND};-E;true>"
    COMMAND ${CMAKE_COMMAND} -E create_symlink libcsm_client.so.${PROJECT_VERSION} ${CSM_CLIENT_SONAME}
    COMMAND ${CMAKE_COMMAND} -E create_symlink ${CSM_CLIENT_SONAME} libcsm_client.so
    WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}
    DEPENDS ${CSM_CLIENT_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/rust/build.rs ${CMAKE_CURRENT_SOURCE_DIR}/rust/Cargo.toml
            ${CMAKE_CURRENT_SOURCE_DIR}/rust/Cargo.lock
    COMMENT "cargo build: the csm Zenoh client" USES_TERMINAL COMMAND_EXPAND_LISTS VERBATIM)
  add_custom_target(csm_client_build ALL DEPENDS ${CSM_CLIENT_SO})
  add_library(csm_client SHARED IMPORTED GLOBAL)
  set_target_properties(csm_client PROPERTIES IMPORTED_LOCATION ${CSM_CLIENT_SO} IMPORTED_SONAME ${CSM_CLIENT_SONAME})
  add_dependencies(csm_client csm_client_build)
  add_library(csm_client_iface INTERFACE)
  target_link_libraries(csm_client_iface INTERFACE csm csm_client)
  add_library(csm::client ALIAS csm_client_iface)
  install(FILES ${CSM_CLIENT_SO} ${CMAKE_CURRENT_BINARY_DIR}/${CSM_CLIENT_SONAME}
    ${CMAKE_CURRENT_BINARY_DIR}/libcsm_client.so DESTINATION ${CMAKE_INSTALL_LIBDIR})
endif()

if(CSM_BUILD_EXAMPLES)
  add_executable(table_loop examples/table_loop.cpp)
  target_link_libraries(table_loop PRIVATE csm::csm)
  add_executable(table_eval examples/table_eval.c)
  target_link_libraries(table_eval PRIVATE csm::csm)
  if(CSM_WITH_CLIENT)
    add_executable(client_loop examples/client_loop.cpp)
    target_link_libraries(client_loop PRIVATE csm::client)
    # The C++ twin of bench/closed_loop.py, on MuJoCo's C library: the mujoco wheel ships its headers and
    # libmujoco (-DCSM_MUJOCO_DIR=$(python -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))"))
    set(CSM_MUJOCO_DIR "" CACHE PATH "MuJoCo's include/ and libmujoco.so*, for the closed_loop example")
    if(CSM_MUJOCO_DIR)
      file(GLOB CSM_MUJOCO_LIB ${CSM_MUJOCO_DIR}/libmujoco.so* ${CSM_MUJOCO_DIR}/lib/libmujoco.so*)
      if(NOT CSM_MUJOCO_LIB OR NOT EXISTS ${CSM_MUJOCO_DIR}/include/mujoco/mujoco.h)
        message(FATAL_ERROR "CSM_MUJOCO_DIR ${CSM_MUJOCO_DIR}: expected include/mujoco/mujoco.h and libmujoco.so*")
      endif()
      list(GET CSM_MUJOCO_LIB 0 CSM_MUJOCO_LIB)
      add_executable(closed_loop examples/closed_loop.cpp)
      target_include_directories(closed_loop PRIVATE ${CSM_MUJOCO_DIR}/include)
      target_link_libraries(closed_loop PRIVATE csm::client ${CSM_MUJOCO_LIB})
    endif()
  endif()
endif()

if(CSM_BUILD_TESTS)
  enable_testing()
  set(CSM_TEST_DATA ${CMAKE_CURRENT_SOURCE_DIR}/../../tests/data)
  # Evaluates a table on states read from stdin: what the Python tests compare bit for bit.
  add_executable(csm_eval tests/csm_eval.c)
  target_link_libraries(csm_eval PRIVATE csm::csm)
  find_package(Threads REQUIRED)
  add_executable(test_table tests/test_table.c)
  target_link_libraries(test_table PRIVATE csm::csm Threads::Threads)
  add_executable(test_hpp tests/test_hpp.cpp)
  target_link_libraries(test_hpp PRIVATE csm::csm)
  target_compile_options(test_hpp PRIVATE -Wall -Wextra)
  if(CSM_WITH_CLIENT)
    add_executable(client_check tests/client_check.cpp)
    target_link_libraries(client_check PRIVATE csm::client)
    add_test(NAME client_decoder COMMAND ${CMAKE_COMMAND} -E env CARGO_TARGET_DIR=${CSM_CARGO_DIR}
             ${CARGO} test --release --locked --manifest-path ${CMAKE_CURRENT_SOURCE_DIR}/rust/Cargo.toml)
  endif()
  add_test(NAME table COMMAND test_table ${CSM_TEST_DATA}/tiny3.csm ${CSM_TEST_DATA}/tiny3.expected
           ${CSM_TEST_DATA}/payloads.expected)
  add_test(NAME hpp COMMAND test_hpp ${CSM_TEST_DATA}/tiny3.csm ${CSM_TEST_DATA}/tiny3.expected)
endif()
