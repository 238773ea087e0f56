// SPDX-License-Identifier: Apache-2.0
// Copy or 2x2 max pool between strided layouts, reference (relayout_avx512*.cpp optimised).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

void relayout_f32_ref(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* yv,
                      const Strided& ys, int c_begin, int c_end) {
  const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
  auto at = [&](int c, int r, int col) { return x[xs.offset + size_t(c) * xs.plane + size_t(r) * xs.row + col]; };
  auto value = [&](int c, int oy, int ox) -> float {
    if (c >= channels) return 0.f;
    if (!pool) return at(c, oy, ox);
    return std::max(std::max(at(c, 2 * oy, 2 * ox), at(c, 2 * oy, 2 * ox + 1)),
                    std::max(at(c, 2 * oy + 1, 2 * ox), at(c, 2 * oy + 1, 2 * ox + 1)));
  };
  for (int c = ys.pairs ? (c_begin & ~1) : c_begin; c < c_end; c += ys.pairs ? 2 : 1)
    for (int oy = 0; oy < oh; ++oy)
      for (int ox = 0; ox < ow; ++ox) {
        if (ys.pairs) {
          uint32_t* y = static_cast<uint32_t*>(yv);
          y[ys.offset + size_t(c / 2) * ys.plane + size_t(oy) * ys.row + ox] =
              bf16_pair(value(c, oy, ox), value(c + 1, oy, ox));
        } else {
          static_cast<float*>(yv)[ys.offset + size_t(c) * ys.plane + size_t(oy) * ys.row + ox] = value(c, oy, ox);
        }
      }
}

}  // namespace dpmt::kernels
