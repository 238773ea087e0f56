// SPDX-License-Identifier: Apache-2.0
#include "engine/handles.h"


namespace dpmt::engine {

HandleSlot HandleTable::slots_[HandleTable::kSlots];

namespace {

// Create and destroy are rare and short: a spin lock, so the engine imports no blocking
// primitive (a real-time host may forbid them; tests check the imports).
std::atomic_flag g_table_lock = ATOMIC_FLAG_INIT;

struct TableLock {
  TableLock() {
    while (g_table_lock.test_and_set(std::memory_order_acquire)) {
    }
  }
  ~TableLock() { g_table_lock.clear(std::memory_order_release); }
};

// handle = generation << 16 | slot << 4 | kind << 1 | 1. Odd, so it is never the address of
// an object and never null; 12 bits of slot, 47 of generation.
constexpr int kSlotShift = 4, kGenShift = 16;
constexpr uint64_t kGenMask = (uint64_t(1) << 47) - 1;

uintptr_t encode(int slot, uint64_t gen, HandleKind kind) {
  return uintptr_t(((gen & kGenMask) << kGenShift) | (uint64_t(slot) << kSlotShift) |
                   (uint64_t(kind) << 1) | 1u);
}

}  // namespace

uintptr_t HandleTable::add(HandleKind kind, void* object, const void* mem, size_t bytes, bool* overlap) {
  if (overlap) *overlap = false;
  TableLock lock;
  const auto* b = static_cast<const unsigned char*>(mem);
  const auto* e = b ? b + bytes : nullptr;
  int free_slot = -1;
  for (int i = 0; i < kSlots; ++i) {
    HandleSlot& s = slots_[i];
    const bool live = (s.generation.load(std::memory_order_relaxed) & 1) != 0;
    if (!live) {
      if (free_slot < 0) free_slot = i;
      continue;
    }
    if (kind == HandleKind::session && s.kind.load(std::memory_order_relaxed) == HandleKind::session && b && s.mem_begin &&
        b < s.mem_end && s.mem_begin < e) {
      if (overlap) *overlap = true;
      return 0;
    }
  }
  if (free_slot < 0) return 0;
  HandleSlot& s = slots_[free_slot];
  s.kind.store(kind, std::memory_order_relaxed);
  s.mem_begin = b;
  s.mem_end = e;
  s.busy.store(0, std::memory_order_relaxed);
  s.object.store(object, std::memory_order_relaxed);
  const uint64_t gen = s.generation.load(std::memory_order_relaxed) + 1;  // odd: live
  s.generation.store(gen, std::memory_order_release);
  return encode(free_slot, gen, kind);
}

HandleSlot* HandleTable::find(uintptr_t handle, HandleKind kind) {
  if ((handle & 1u) == 0) return nullptr;
  if (HandleKind((handle >> 1) & 7u) != kind) return nullptr;
  const int slot = int((handle >> kSlotShift) & 0xfffu);
  const uint64_t gen = uint64_t(handle) >> kGenShift;
  HandleSlot& s = slots_[slot];
  const uint64_t now = s.generation.load(std::memory_order_acquire);
  if ((now & 1) == 0 || (now & kGenMask) != gen || s.kind.load(std::memory_order_relaxed) != kind) return nullptr;
  return &s;
}

void HandleTable::remove(uintptr_t handle) {
  TableLock lock;
  const int slot = int((handle >> kSlotShift) & 0xfffu);
  HandleSlot& s = slots_[slot];
  s.object.store(nullptr, std::memory_order_relaxed);
  s.mem_begin = s.mem_end = nullptr;
  s.generation.store(s.generation.load(std::memory_order_relaxed) + 1, std::memory_order_release);  // even
}

}  // namespace dpmt::engine
