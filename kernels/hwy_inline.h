// What the portable vector path's files (kernels/*_hwy.cpp) share: Highway's namespace, the
// float vector of the build's static target and its lane count. Include only from *_hwy.cpp
// files (their CMake flags select the target); internal linkage.
#pragma once

#include <hwy/highway.h>

#include <cstddef>

HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

namespace hn = hwy::HWY_NAMESPACE;
#if defined(__x86_64__)
static_assert(HWY_STATIC_TARGET == HWY_AVX2, "the x86-64 build of the *_hwy.cpp files must target Highway's AVX2 "
                                             "(CMake flags: without -mpclmul -maes Highway drops to SSSE3)");
#endif
using D = hn::ScalableTag<float>;
using V = hn::Vec<D>;
constexpr size_t kL = hn::MaxLanes(D());  // 8 on AVX2, 4 on NEON

}  // namespace
}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
