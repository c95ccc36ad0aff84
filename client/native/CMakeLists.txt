# libcsm: csm tables in process (C, C++17), on the same kernel as the Python extension (../csm_kernel.c).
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

set(CSM_KERNEL_DIR ${CMAKE_CURRENT_SOURCE_DIR}/..)
option(CSM_BUILD_TESTS "Build the tests" ON)
option(CSM_BUILD_EXAMPLES "Build the examples" ON)

# The Python extension's flags: the same arithmetic, so the same bits (no contraction into FMA).
set(CSM_KERNEL_FLAGS -O3 -ffp-contract=off)

add_library(csm SHARED src/table.c ${CSM_KERNEL_DIR}/csm_kernel.c ${CSM_KERNEL_DIR}/csm_plan.c)
add_library(csm::csm ALIAS csm)
target_include_directories(csm
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
  PRIVATE ${CSM_KERNEL_DIR})
target_compile_options(csm PRIVATE ${CSM_KERNEL_FLAGS} -Wall -Wextra)
target_link_libraries(csm PRIVATE m)
set_target_properties(csm PROPERTIES VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}
  C_VISIBILITY_PRESET default)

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

if(CSM_BUILD_EXAMPLES)
  add_executable(table_loop examples/table_loop.cpp)
  target_link_libraries(table_loop PRIVATE csm::csm)
  add_executable(table_eval examples/table_eval.c)
  target_link_libraries(table_eval PRIVATE csm::csm)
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
  add_test(NAME table COMMAND test_table ${CSM_TEST_DATA}/tiny3.csm ${CSM_TEST_DATA}/tiny3.expected)
  add_test(NAME hpp COMMAND test_hpp ${CSM_TEST_DATA}/tiny3.csm ${CSM_TEST_DATA}/tiny3.expected)
endif()
