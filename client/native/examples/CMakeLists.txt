# The examples, built against an installed csm:
#   cmake -S client/native/examples -B build-examples -DCMAKE_PREFIX_PATH=P && cmake --build build-examples
# closed_loop (the C++ twin of bench/closed_loop.py) needs the Zenoh client and MuJoCo's C library, which the
# mujoco wheel ships (include/mujoco/mujoco.h, libmujoco.so.*):
#   -DCSM_MUJOCO_DIR=$(python -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))")
cmake_minimum_required(VERSION 3.16)
project(csm_examples LANGUAGES C CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(csm 0.3 REQUIRED)
add_executable(table_eval table_eval.c)
target_link_libraries(table_eval PRIVATE csm::csm)
add_executable(table_loop table_loop.cpp)
target_link_libraries(table_loop PRIVATE csm::csm)
if(TARGET csm::client)  # installed with the Zenoh client
  add_executable(client_loop client_loop.cpp)
  target_link_libraries(client_loop PRIVATE csm::client)
  set(CSM_MUJOCO_DIR "" CACHE PATH "MuJoCo's include/ and libmujoco.so*, for the closed_loop example")
  if(CSM_MUJOCO_DIR)
    file(GLOB CSM_MUJOCO_LIB ${CSM_MUJOCO_DIR}/libmujoco.so* ${CSM_MUJOCO_DIR}/lib/libmujoco.so*)
    if(NOT CSM_MUJOCO_LIB OR NOT EXISTS ${CSM_MUJOCO_DIR}/include/mujoco/mujoco.h)
      message(FATAL_ERROR "CSM_MUJOCO_DIR ${CSM_MUJOCO_DIR}: expected include/mujoco/mujoco.h and libmujoco.so*")
    endif()
    list(GET CSM_MUJOCO_LIB 0 CSM_MUJOCO_LIB)
    add_executable(closed_loop closed_loop.cpp)
    target_include_directories(closed_loop PRIVATE ${CSM_MUJOCO_DIR}/include)
    target_link_libraries(closed_loop PRIVATE csm::client ${CSM_MUJOCO_LIB})
  endif()
endif()
