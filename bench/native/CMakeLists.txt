# libcsm against Pinocchio's C++ in one program (python -m bench.native configures and runs it).
#   -DPIN_PREFIX: the pin wheel's cmeel.prefix (Pinocchio, Boost and, from cmeel-eigen and
#   cmeel-urdfdom-headers, Eigen and the URDF headers)
cmake_minimum_required(VERSION 3.16)
project(csm_bench_native LANGUAGES C CXX)
set(CMAKE_CXX_STANDARD 17)
set(CSM_BUILD_TESTS OFF CACHE BOOL "" FORCE)
set(CSM_BUILD_EXAMPLES OFF CACHE BOOL "" FORCE)
set(CSM_WITH_CLIENT OFF CACHE BOOL "" FORCE)
add_subdirectory(${CMAKE_CURRENT_SOURCE_DIR}/../../client/native ${CMAKE_CURRENT_BINARY_DIR}/csm)
add_executable(bench_native bench.cpp)
# The wheel's flags: plain x86-64 (no -march=native, which breaks Eigen's layout against the wheel), and the
# algorithms compiled here, header-only, at -O3.
target_compile_options(bench_native PRIVATE -O3 -DNDEBUG -DBOOST_MPL_LIMIT_LIST_SIZE=30
  -DBOOST_MPL_LIMIT_VECTOR_SIZE=30 -DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS -DBOOST_FUSION_INVOKE_MAX_ARITY=12
  -DPINOCCHIO_WITH_URDFDOM)
target_include_directories(bench_native SYSTEM PRIVATE ${PIN_PREFIX}/include ${PIN_PREFIX}/include/eigen3
  ${PIN_PREFIX}/include/urdfdom_headers)
target_link_directories(bench_native PRIVATE ${PIN_PREFIX}/lib)
target_link_libraries(bench_native PRIVATE csm::csm pinocchio_parsers pinocchio_default urdfdom_model
  boost_filesystem boost_serialization ${CMAKE_DL_LIBS})
set_target_properties(bench_native PROPERTIES BUILD_RPATH "${PIN_PREFIX}/lib")
# libcsm with a payload and a gravity vector, beside the call without (no Pinocchio).
add_executable(bench_payload payload.c)
target_compile_options(bench_payload PRIVATE -O2 -Wall -Wextra)
target_link_libraries(bench_payload PRIVATE csm::csm)
