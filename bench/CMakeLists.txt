# SPDX-License-Identifier: Apache-2.0
find_package(benchmark REQUIRED)

add_executable(dpmt_bench bench_engine.cpp)
target_link_libraries(dpmt_bench PRIVATE dpmt_static benchmark::benchmark)
target_include_directories(dpmt_bench PRIVATE ${CMAKE_SOURCE_DIR} ${DPMT_GEN_DIR})

# Latency tool behind bench/compare: engine percentiles, allocation count, and oneDNN sgemm
# as this machine's practical fp32 peak.
add_executable(dpmt_latency latency.cpp read_bandwidth.cpp jitter_probe.cpp ${CMAKE_SOURCE_DIR}/tests/cpp/alloc_counter.cpp)
target_link_libraries(dpmt_latency PRIVATE dpmt_static dnnl)
target_include_directories(dpmt_latency PRIVATE ${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/tests/cpp)

# Soak: mixed operations on one session; RSS at start and end and a bit-identity probe (not a test).
add_executable(dpmt_soak soak.cpp)
target_link_libraries(dpmt_soak PRIVATE dpmt_static)
