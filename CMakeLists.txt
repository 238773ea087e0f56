# SPDX-License-Identifier: Apache-2.0
cmake_minimum_required(VERSION 3.18)
# The version is defined once, in include/dpmt/dpmt.h.
file(STRINGS ${CMAKE_CURRENT_SOURCE_DIR}/include/dpmt/dpmt.h DPMT_VERSION_LINES REGEX "^#define DPMT_VERSION_(MAJOR|MINOR|PATCH) ")
foreach(part MAJOR MINOR PATCH)
  string(REGEX MATCH "DPMT_VERSION_${part} ([0-9]+)" _ "${DPMT_VERSION_LINES}")
  set(DPMT_VERSION_${part} ${CMAKE_MATCH_1})
endforeach()
project(dpmt VERSION ${DPMT_VERSION_MAJOR}.${DPMT_VERSION_MINOR}.${DPMT_VERSION_PATCH} LANGUAGES C CXX)
include(GNUInstallDirs)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(DPMT_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(DPMT_TSAN "Build with ThreadSanitizer" OFF)
option(DPMT_BUILD_BENCH "Build the Google Benchmark harness" ON)
option(DPMT_BUILD_TESTS "Build the GoogleTest suite" ON)
option(DPMT_ENGINE_ONLY "Only the engine library and its C++ tests (cross builds: scripts/cross-test.sh)" OFF)
option(DPMT_FUZZ "Build the libFuzzer targets in fuzz/ (clang; ASan + UBSan); see scripts/fuzz.sh" OFF)

# The undefined-behaviour checks: UBSan's default group plus the float checks it leaves out
# (a float-to-int conversion out of range, a float division by zero), and with clang the
# bounds and nullability checks. Not enabled: unsigned-integer-overflow and
# implicit-conversion, which flag well-defined arithmetic (hashes, RNGs in the standard library).
set(DPMT_UBSAN_CHECKS undefined,float-cast-overflow,float-divide-by-zero)
if(CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  set(DPMT_UBSAN_CHECKS ${DPMT_UBSAN_CHECKS},local-bounds,nullability)
endif()
if(DPMT_SANITIZE OR DPMT_FUZZ)
  add_compile_options(-fsanitize=address,${DPMT_UBSAN_CHECKS} -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=address,${DPMT_UBSAN_CHECKS})
endif()
if(DPMT_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "DPMT_FUZZ needs clang (CXX=clang++-14); scripts/fuzz.sh sets it")
  endif()
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()
if(DPMT_TSAN)
  add_compile_options(-fsanitize=thread -fno-omit-frame-pointer)
  add_link_options(-fsanitize=thread)
endif()
add_compile_options(-Wall -Wextra)

if(NOT DPMT_ENGINE_ONLY)
  find_package(FlatBuffers REQUIRED)
endif()
find_program(FLATC flatc REQUIRED)
find_package(PkgConfig REQUIRED)
find_package(Threads REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)

# FlatBuffers C++ code is generated at build time, never committed.
set(DPMT_GEN_DIR ${CMAKE_BINARY_DIR}/generated)
add_custom_command(
  OUTPUT ${DPMT_GEN_DIR}/dpmt_generated.h
  COMMAND ${FLATC} --cpp --gen-object-api -o ${DPMT_GEN_DIR} ${CMAKE_SOURCE_DIR}/schema/dpmt.fbs
  DEPENDS ${CMAKE_SOURCE_DIR}/schema/dpmt.fbs
  COMMENT "flatc: generating dpmt_generated.h")
add_custom_target(dpmt_schema DEPENDS ${DPMT_GEN_DIR}/dpmt_generated.h)

# gcc's maybe-uninitialized is noisy on the intrinsics code (clang has no such warning).
set(DPMT_NO_MAYBE_UNINIT "")
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  set(DPMT_NO_MAYBE_UNINIT "-Wno-maybe-uninitialized")
endif()
# Kernels, one file per operation, instruction set and tile (kernels/conv_table.h ranks the
# convolutions and lists the instruction sets): plain references and layouts, *_avx512.cpp
# compiled for AVX-512F, *_avx512_bf16.cpp for AVX512-BF16 and *_avx512_vnni.cpp for AVX512-VNNI (x86-64 only), and *_hwy.cpp, the
# portable vector path written with Google Highway, compiled for AVX2 + FMA on x86-64 and for
# NEON on aarch64 (all dispatched at run time, kernels/conv_table.cpp).
set(DPMT_KERNEL_SOURCES kernels/conv_table.cpp kernels/hwy_table.cpp kernels/cpu.cpp kernels/conv_phase_split.cpp
  kernels/conv_layouts.cpp kernels/conv_reference.cpp kernels/relayout_ref.cpp kernels/matvec_ref.cpp kernels/lstm_ref.cpp
  kernels/preprocess_ref.cpp kernels/conv_direct_8x32_hwy.cpp kernels/conv_pixel_tiles_8x32_hwy.cpp
  kernels/conv_channel_major_32_hwy.cpp kernels/conv_winograd_2x2_3x3_hwy.cpp kernels/ops_hwy.cpp)
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64|amd64")
  set(DPMT_X86 ON)
  list(APPEND DPMT_KERNEL_SOURCES
    kernels/conv_pixel_tiles_8x32_avx512.cpp kernels/conv_channel_major_32_avx512.cpp kernels/conv_direct_8x32_avx512.cpp
    kernels/conv_winograd_2x2_3x3_avx512.cpp kernels/relayout_avx512.cpp kernels/matvec_avx512.cpp
    kernels/lstm_avx512.cpp kernels/preprocess_avx512.cpp
    kernels/conv_pixel_tiles_8x32_avx512_bf16.cpp kernels/conv_channel_major_32_avx512_bf16.cpp
    kernels/conv_direct_8x32_avx512_bf16.cpp kernels/conv_winograd_2x2_3x3_avx512_bf16.cpp
    kernels/relayout_avx512_bf16.cpp kernels/matvec_avx512_bf16.cpp kernels/matvec_w16_avx512.cpp
    kernels/matvec_w8_avx512.cpp kernels/matvec_w8_avx512_vnni.cpp)
else()
  set(DPMT_X86 OFF)
endif()
find_path(DPMT_HWY_INCLUDE hwy/highway.h REQUIRED)
add_library(dpmt_kernels OBJECT ${DPMT_KERNEL_SOURCES})
target_include_directories(dpmt_kernels PUBLIC ${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/include)
target_include_directories(dpmt_kernels PRIVATE ${DPMT_HWY_INCLUDE})
foreach(f ${DPMT_KERNEL_SOURCES})
  if(f MATCHES "_avx512_vnni\\.cpp$")
    set_source_files_properties(${f} PROPERTIES COMPILE_OPTIONS
      "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mavx512vnni;-mfma;-mavx2;${DPMT_NO_MAYBE_UNINIT}")
  elseif(f MATCHES "_avx512_bf16\\.cpp$")
    set_source_files_properties(${f} PROPERTIES COMPILE_OPTIONS
      "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mavx512bf16;-mfma;-mavx2;${DPMT_NO_MAYBE_UNINIT}")
  elseif(f MATCHES "_avx512\\.cpp$")
    set_source_files_properties(${f} PROPERTIES COMPILE_OPTIONS
      "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mfma;-mavx2;${DPMT_NO_MAYBE_UNINIT}")
  elseif(f MATCHES "_hwy\\.cpp$" AND DPMT_X86)
    # Highway's AVX2 target: AVX2, FMA, F16C, BMI1/2, LZCNT, PCLMUL and AES (cpu_has_avx2 checks them;
    # without PCLMUL and AES Highway silently falls back to SSSE3, 4 lanes and no FMA).
    set_source_files_properties(${f} PROPERTIES COMPILE_OPTIONS
      "-mavx2;-mfma;-mf16c;-mbmi;-mbmi2;-mlzcnt;-mpclmul;-maes;-ffp-contract=off;${DPMT_NO_MAYBE_UNINIT}")
  else()
    # The plain references and the generic files: every product and sum rounded on its own, as
    # their contracts say (aarch64 compilers otherwise fuse them into multiply-adds).
    set_source_files_properties(${f} PROPERTIES COMPILE_OPTIONS "-ffp-contract=off;${DPMT_NO_MAYBE_UNINIT}")
  endif()
endforeach()

set(DPMT_ENGINE_SOURCES engine/model_file.cpp engine/prepare.cpp engine/plan.cpp engine/spatial_encoder.cpp
    engine/recurrent.cpp engine/window.cpp engine/decoder.cpp engine/preprocess.cpp engine/session.cpp engine/thread_pool.cpp engine/handles.cpp engine/geometry.cpp
    engine/c_api.cpp engine/c_api_session.cpp engine/status.cpp engine/stages.cpp engine/tracker.cpp
    engine/correction.cpp)
add_library(dpmt SHARED ${DPMT_ENGINE_SOURCES} $<TARGET_OBJECTS:dpmt_kernels>)
add_library(dpmt_static STATIC ${DPMT_ENGINE_SOURCES} $<TARGET_OBJECTS:dpmt_kernels>)
foreach(t dpmt dpmt_static)
  add_dependencies(${t} dpmt_schema)
  target_include_directories(${t} PUBLIC $<BUILD_INTERFACE:${CMAKE_SOURCE_DIR}/include>
                                         $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
                                  PRIVATE ${CMAKE_SOURCE_DIR} ${DPMT_GEN_DIR})
  if(DPMT_ENGINE_ONLY)  # the generated reader is header-only: only flatbuffers' headers are needed
    target_include_directories(${t} SYSTEM PRIVATE ${DPMT_FLATBUFFERS_INCLUDE})
    target_link_libraries(${t} PRIVATE Eigen3::Eigen PUBLIC Threads::Threads)
  else()
    target_link_libraries(${t} PRIVATE flatbuffers::flatbuffers_shared Eigen3::Eigen PUBLIC Threads::Threads)
  endif()
endforeach()
set_target_properties(dpmt PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON
  VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
add_library(dpmt::dpmt ALIAS dpmt)

if(NOT DPMT_ENGINE_ONLY)
# The CLI's rooms (cli/README.md, "Source layout"): the commands, the input registry, the
# tracking loop, the sinks and the atomic outputs; the readers are libraries of their own.
add_library(dpmt_cli_error STATIC cli/error.cpp)
target_include_directories(dpmt_cli_error PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(dpmt_cli_error PUBLIC dpmt_static)
add_executable(dpmt_cli cli/dpmt_main.cpp cli/track.cpp cli/acquisition.cpp cli/tracking.cpp
  cli/sinks.cpp cli/summary.cpp cli/columns.cpp cli/atomic_output.cpp cli/recon_export.cpp)
set_target_properties(dpmt_cli PROPERTIES OUTPUT_NAME dpmt)
# Option parsing and JSON output: CLI11 and nlohmann-json (Debian: libcli11-dev, nlohmann-json3-dev).
find_package(CLI11 CONFIG REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
target_link_libraries(dpmt_cli PRIVATE dpmt_cli_error dpmt_static CLI11::CLI11 nlohmann_json::nlohmann_json)
target_include_directories(dpmt_cli PRIVATE ${CMAKE_SOURCE_DIR})
# `dpmt track` reads NIfTI-1/NIfTI-2 stacks (.nii, .nii.gz) with nifti_clib's nifti2 library
# (Debian: libnifti2-dev, libznz-dev, zlib1g-dev). Its shipped NIFTIConfig.cmake points at
# /usr/lib instead of the multiarch directory, so the pieces are found one by one.
find_path(DPMT_NIFTI_INCLUDE_DIR nifti2_io.h PATH_SUFFIXES nifti)
find_library(DPMT_NIFTI2_LIBRARY nifti2)
find_library(DPMT_ZNZ_LIBRARY znz)
find_package(ZLIB)
if(DPMT_NIFTI_INCLUDE_DIR AND DPMT_NIFTI2_LIBRARY AND DPMT_ZNZ_LIBRARY AND ZLIB_FOUND)
  # The stack reader (its own checks over libnifti's header handling and zlib), shared by the
  # CLI, its tests and the fuzzer.
  add_library(dpmt_nifti STATIC cli/nifti_stack.cpp cli/byte_stream.cpp)
  target_include_directories(dpmt_nifti SYSTEM PUBLIC ${DPMT_NIFTI_INCLUDE_DIR})
  target_include_directories(dpmt_nifti PUBLIC ${CMAKE_SOURCE_DIR})
  target_compile_definitions(dpmt_nifti PUBLIC DPMT_HAVE_NIFTI=1 HAVE_ZLIB=1)
  target_link_libraries(dpmt_nifti PUBLIC dpmt_cli_error ${DPMT_NIFTI2_LIBRARY} ${DPMT_ZNZ_LIBRARY} ZLIB::ZLIB m)
  target_link_libraries(dpmt_cli PRIVATE dpmt_nifti)
  target_sources(dpmt_cli PRIVATE cli/input_nifti.cpp cli/slice_order.cpp)
else()
  message(WARNING "nifti_clib (nifti2, znz) or zlib not found: `dpmt track` is built without NIfTI input "
                  "(install libnifti2-dev, libznz-dev, zlib1g-dev)")
endif()
# ISMRMRD image input (Debian: libismrmrd-dev, which brings HDF5).
find_package(ISMRMRD CONFIG QUIET)
if(ISMRMRD_FOUND OR TARGET ISMRMRD::ISMRMRD)
  add_library(dpmt_ismrmrd STATIC cli/ismrmrd_stack.cpp)
  target_include_directories(dpmt_ismrmrd PUBLIC ${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/include)
  target_compile_definitions(dpmt_ismrmrd PUBLIC DPMT_HAVE_ISMRMRD=1)
  target_link_libraries(dpmt_ismrmrd PUBLIC dpmt_cli_error ISMRMRD::ISMRMRD)
  target_link_libraries(dpmt_cli PRIVATE dpmt_ismrmrd)
  target_sources(dpmt_cli PRIVATE cli/input_ismrmrd.cpp)
else()
  message(WARNING "libismrmrd not found: `dpmt track` is built without ISMRMRD input (install libismrmrd-dev)")
endif()

if(DPMT_FUZZ)
  add_executable(fuzz_model fuzz/fuzz_model.cpp)
  target_link_libraries(fuzz_model PRIVATE dpmt_static)
  target_link_options(fuzz_model PRIVATE -fsanitize=fuzzer)
  if(TARGET dpmt_nifti)
    add_executable(fuzz_nifti fuzz/fuzz_nifti.cpp)
    target_link_libraries(fuzz_nifti PRIVATE dpmt_nifti)
    target_link_options(fuzz_nifti PRIVATE -fsanitize=fuzzer)
  endif()
  if(TARGET dpmt_ismrmrd)
    add_executable(fuzz_ismrmrd fuzz/fuzz_ismrmrd.cpp)
    target_link_libraries(fuzz_ismrmrd PRIVATE dpmt_ismrmrd)
    target_link_options(fuzz_ismrmrd PRIVATE -fsanitize=fuzzer)
  endif()
endif()

# Install: the shared library, the headers, the CLI, a CMake package (find_package(dpmt),
# target dpmt::dpmt) and a pkg-config file (dpmt.pc).
include(CMakePackageConfigHelpers)
install(TARGETS dpmt EXPORT dpmtTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(DIRECTORY include/dpmt DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
# The shipped models with their READMEs (terms) and training configs; not the checkpoints.
install(DIRECTORY models/ DESTINATION ${CMAKE_INSTALL_DATADIR}/dpmt/models
  FILES_MATCHING PATTERN "*.dpmt" PATTERN "README.md" PATTERN "train_config.json")
install(TARGETS dpmt_cli RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
set(DPMT_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/dpmt)
install(EXPORT dpmtTargets NAMESPACE dpmt:: DESTINATION ${DPMT_CMAKE_DIR})
configure_package_config_file(cmake/dpmtConfig.cmake.in ${CMAKE_BINARY_DIR}/dpmtConfig.cmake
  INSTALL_DESTINATION ${DPMT_CMAKE_DIR})
write_basic_package_version_file(${CMAKE_BINARY_DIR}/dpmtConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_BINARY_DIR}/dpmtConfig.cmake ${CMAKE_BINARY_DIR}/dpmtConfigVersion.cmake
  DESTINATION ${DPMT_CMAKE_DIR})
# relocatable: the prefix is found from the .pc file's own location
file(RELATIVE_PATH DPMT_PC_TO_PREFIX /${CMAKE_INSTALL_LIBDIR}/pkgconfig /)
string(REGEX REPLACE "/$" "" DPMT_PC_TO_PREFIX "${DPMT_PC_TO_PREFIX}")
configure_file(cmake/dpmt.pc.in ${CMAKE_BINARY_DIR}/dpmt.pc @ONLY)
install(FILES ${CMAKE_BINARY_DIR}/dpmt.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

endif()  # NOT DPMT_ENGINE_ONLY

enable_testing()
if(DPMT_BUILD_TESTS AND EXISTS ${CMAKE_SOURCE_DIR}/tests/CMakeLists.txt)
  add_subdirectory(tests)
endif()
if(DPMT_BUILD_BENCH AND NOT DPMT_ENGINE_ONLY AND EXISTS ${CMAKE_SOURCE_DIR}/bench/CMakeLists.txt)
  add_subdirectory(bench)
endif()
if(DPMT_ENGINE_ONLY)
  return()
endif()

# Example host program: C only, against the shared library.
add_executable(dpmt_example_host examples/host.c)
set_target_properties(dpmt_example_host PROPERTIES C_STANDARD 11)
target_link_libraries(dpmt_example_host PRIVATE dpmt m)
if(DPMT_SANITIZE OR DPMT_FUZZ)
  # The sanitizers' C++ runtime parts (UBSan's vptr checks in libdpmt) come with the C++ driver.
  set_target_properties(dpmt_example_host PROPERTIES LINKER_LANGUAGE CXX)
endif()
if(DPMT_BUILD_TESTS)
  add_test(NAME example_host COMMAND dpmt_example_host ${CMAKE_BINARY_DIR}/test_models/small.dpmt 15)
  set_tests_properties(example_host PROPERTIES FIXTURES_REQUIRED test_models PASS_REGULAR_EXPRESSION "ok\n")
  # Install into a temporary prefix and build the example against the installed package.
  # (Not in sanitizer builds: their libdpmt needs the sanitizer runtimes in every host.)
  if(NOT DPMT_SANITIZE AND NOT DPMT_TSAN AND NOT DPMT_FUZZ)
    add_test(NAME installed_package COMMAND ${CMAKE_SOURCE_DIR}/tests/install/run.sh ${CMAKE_BINARY_DIR}
             ${CMAKE_BINARY_DIR}/test_models/small.dpmt)
    set_tests_properties(installed_package PROPERTIES FIXTURES_REQUIRED test_models)
  endif()
endif()
