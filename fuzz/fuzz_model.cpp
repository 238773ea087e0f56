// SPDX-License-Identifier: Apache-2.0
// libFuzzer target: a model file from bytes, then everything a host does with it. Load
// (verification), every query, a session's memory plan, create, a push of a slice, a lost slice,
// advance, reset, the first self-test, destroy. Any crash, sanitizer report, leak or hang is a
// finding; error statuses are expected.
#include <cstddef>
#include <cstdint>
#include <vector>

#include "dpmt/dpmt.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  dpmt_model* m = nullptr;
  if (dpmt_model_load_buffer(data, size, &m) != DPMT_OK) return 0;
  dpmt_model_info info{};
  if (dpmt_model_get_info(m, &info) == DPMT_OK) {
    for (int i = 0; i < info.num_blocks; ++i) {
      dpmt_block_info b{};
      dpmt_model_get_block(m, i, &b);
      dpmt_model_block_kernel(m, i);
    }
    const char* v = nullptr;
    dpmt_model_get_provenance(m, "converter", &v);
    if (info.num_self_tests > 0 && info.input_size <= 64) {
      dpmt_self_test_result r{};
      dpmt_model_run_self_test(m, 0, &r);
    }
    dpmt_session_config cfg{0, 3, 1, DPMT_PRECISION_FP32, 0};
    size_t bytes = 0, align = 0;
    dpmt_session* s = nullptr;
    if (info.input_size <= 64 && dpmt_session_memory_size(m, &cfg, &bytes, &align) == DPMT_OK &&
        bytes < (size_t(256) << 20) && dpmt_session_create(m, &cfg, nullptr, 0, &s) == DPMT_OK) {
      // A slice at 1.5x the canvas pixel size, from the input's own bytes, with a disc mask.
      const int n = 24;
      std::vector<float> px(size_t(n) * n);
      std::vector<uint8_t> mask(px.size());
      for (size_t i = 0; i < px.size(); ++i) {
        px[i] = float(data[i % size]);
        const int a = int(i) / n - n / 2, b = int(i) % n - n / 2;
        mask[i] = a * a + b * b < 64;
      }
      dpmt_slice sl{};
      sl.pixels = px.data();
      sl.size_a = sl.size_b = n;
      sl.stride_a = n;
      sl.stride_b = 1;
      sl.spacing_a_mm = sl.spacing_b_mm = 1.5f * info.field_of_view_mm / float(info.input_size);
      if (info.centring == DPMT_CENTRING_SLICE_MASK) sl.mask = mask.data();
      dpmt_result r{};
      dpmt_session_push(s, &sl, &r);
      dpmt_session_advance(s);
      dpmt_session_push_lost(s, &r);
      dpmt_session_reset(s);
      dpmt_session_push(s, &sl, &r);
      dpmt_session_destroy(&s);
    }
  }
  dpmt_model_destroy(&m);
  return 0;
}
