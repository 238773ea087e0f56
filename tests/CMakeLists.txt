# SPDX-License-Identifier: Apache-2.0
if(DPMT_ENGINE_ONLY AND CMAKE_CROSSCOMPILING)
  # GoogleTest from Debian's sources (libgtest-dev ships them), built by the cross compiler.
  set(INSTALL_GTEST OFF CACHE BOOL "" FORCE)
  add_subdirectory(/usr/src/googletest ${CMAKE_BINARY_DIR}/googletest EXCLUDE_FROM_ALL)
  if(NOT TARGET GTest::gtest_main)
    add_library(GTest::gtest_main ALIAS gtest_main)
  endif()
else()
  find_package(GTest REQUIRED)
endif()
find_package(Python3 COMPONENTS Interpreter)
set(DPMT_PYTHON /usr/bin/python3 CACHE FILEPATH "Debian python with torch/numpy (the first python3 on PATH may lack them)")

# Test models are converted from freshly initialised reference models at test time.
set(DPMT_TEST_MODELS ${CMAKE_BINARY_DIR}/test_models)
add_test(NAME make_test_models
  COMMAND ${CMAKE_COMMAND} -E env DPMT_OUT=${DPMT_TEST_MODELS}
          ${DPMT_PYTHON} ${CMAKE_SOURCE_DIR}/tests/make_test_models.py ${DPMT_TEST_MODELS})
set_tests_properties(make_test_models PROPERTIES FIXTURES_SETUP test_models)

add_executable(dpmt_tests
  cpp/test_kernels.cpp cpp/test_misuse.cpp cpp/test_model_files.cpp cpp/test_correction.cpp cpp/test_session.cpp cpp/test_thread_pool.cpp
  cpp/test_cpp_api.cpp)
target_link_libraries(dpmt_tests PRIVATE dpmt_static GTest::gtest_main Threads::Threads)
target_include_directories(dpmt_tests PRIVATE ${CMAKE_SOURCE_DIR} ${DPMT_GEN_DIR})
add_dependencies(dpmt_tests dpmt_schema)
find_package(Threads REQUIRED)
target_link_libraries(dpmt_tests PRIVATE Threads::Threads)
target_compile_definitions(dpmt_tests PRIVATE DPMT_TEST_MODELS="${DPMT_TEST_MODELS}"
                                             DPMT_TEST_DATA="${CMAKE_SOURCE_DIR}/tests/cpp/data")
include(GoogleTest)
gtest_discover_tests(dpmt_tests PROPERTIES FIXTURES_REQUIRED test_models DISCOVERY_TIMEOUT 60)

# Allocation counting replaces malloc, which sanitizers also do: not built with them.
if(NOT DPMT_SANITIZE AND NOT DPMT_TSAN)
  add_executable(dpmt_alloc_tests cpp/test_alloc.cpp cpp/alloc_counter.cpp)
  target_link_libraries(dpmt_alloc_tests PRIVATE dpmt_static GTest::gtest_main)
  target_include_directories(dpmt_alloc_tests PRIVATE ${CMAKE_SOURCE_DIR})
  target_compile_definitions(dpmt_alloc_tests PRIVATE DPMT_TEST_MODELS="${DPMT_TEST_MODELS}")
  gtest_discover_tests(dpmt_alloc_tests PROPERTIES FIXTURES_REQUIRED test_models DISCOVERY_TIMEOUT 60)
endif()

# No locks: the engine library imports no lock or wait primitive at all (the push path is
# additionally checked for system calls under seccomp in dpmt_alloc_tests).
add_test(NAME engine_imports_no_locks
  COMMAND sh -c "! ${CMAKE_NM} -D --undefined-only $<TARGET_FILE:dpmt> | grep -E 'pthread_(mutex|cond|rwlock|spin)|sem_(wait|timedwait)|futex|mtx_lock'")

if(DPMT_ENGINE_ONLY)
  return()
endif()

# The NIfTI reader on its own, for the crafted-file and corpus tests (tests/python/test_nifti_reader.py).
if(TARGET dpmt_nifti)
  add_executable(dpmt_read_stack tools/read_stack.cpp)
  target_link_libraries(dpmt_read_stack PRIVATE dpmt_nifti)
endif()

# The ISMRMRD reader on its own (tests/python/test_ismrmrd.py).
if(TARGET dpmt_ismrmrd)
  add_executable(dpmt_read_ismrmrd tools/read_ismrmrd.cpp)
  target_link_libraries(dpmt_read_ismrmrd PRIVATE dpmt_ismrmrd)
endif()

# ITK's own reader of the exported .tfm files (its own directory: ITK's use-file adds include
# paths and IO factory registration to everything in the directory it is included from).
add_subdirectory(itk)

# The transform file writers on their own (tests/python/test_recon_export.py).
add_executable(dpmt_export_roundtrip tools/export_roundtrip.cpp ${CMAKE_SOURCE_DIR}/cli/recon_export.cpp)
target_include_directories(dpmt_export_roundtrip PRIVATE ${CMAKE_SOURCE_DIR})
