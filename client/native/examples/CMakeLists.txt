# The examples, built against an installed csm:
#   cmake -S client/native/examples -B build-examples -DCMAKE_PREFIX_PATH=P && cmake --build build-examples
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
endif()
