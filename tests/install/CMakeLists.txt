# SPDX-License-Identifier: Apache-2.0
# A host project that uses an installed dpmt through its CMake package (tests/install/run.sh).
cmake_minimum_required(VERSION 3.18)
project(dpmt_consumer LANGUAGES C)
find_package(dpmt ${DPMT_WANTED} REQUIRED)
add_executable(host ${DPMT_EXAMPLE})
target_link_libraries(host PRIVATE dpmt::dpmt m)
