// SPDX-License-Identifier: Apache-2.0
// Handles of the C API: a fixed table of slots with generation counters (docs/DESIGN.md,
// "Handles").
//
// A dpmt_model*, dpmt_session* or dpmt_tracker* that the API hands out is not the address of the object: it
// encodes a slot index, the slot's generation and the handle's kind. Every call looks the
// handle up in the table, so a destroyed handle, a copy of one, a model handle passed as a
// session or a made-up value is recognised without reading the memory the object had. A slot
// also carries the session's busy flag (concurrent calls on one session are an error, not a
// race) and the bytes the session occupies (two live sessions over the same memory are refused).
//
// The table is static: lookups never allocate or lock; create and destroy take a spin lock.
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>

namespace dpmt::engine {

enum class HandleKind : uint32_t { model = 1, session = 2, tracker = 3 };

struct HandleSlot {
  std::atomic<uint64_t> generation{0};  // odd while the slot is live
  std::atomic<void*> object{nullptr};
  std::atomic<int> busy{0};             // sessions: a call is running
  std::atomic<HandleKind> kind{HandleKind::model};
  const unsigned char* mem_begin = nullptr;  // sessions: the memory the session occupies
  const unsigned char* mem_end = nullptr;
};

class HandleTable {
 public:
  static constexpr int kSlots = 4096;  // live models + sessions at one time

  // Registers `object`; returns the opaque handle value, or 0 when every slot is taken.
  // For a session, [mem, mem + bytes) is recorded; `*overlap` is set (and 0 returned) when it
  // overlaps the memory of a live session.
  static uintptr_t add(HandleKind kind, void* object, const void* mem, size_t bytes, bool* overlap);
  // The slot of a live handle of that kind, or null (never reads freed memory).
  static HandleSlot* find(uintptr_t handle, HandleKind kind);
  // Retires the handle: later lookups of it (and of any copy) fail.
  static void remove(uintptr_t handle);

 private:
  static HandleSlot slots_[kSlots];
};

// Holds a session's busy flag for the duration of one call.
class BusyGuard {
 public:
  explicit BusyGuard(HandleSlot* s) : slot_(s), held_(s->busy.exchange(1, std::memory_order_acquire) == 0) {}
  ~BusyGuard() {
    if (held_) slot_->busy.store(0, std::memory_order_release);
  }
  BusyGuard(const BusyGuard&) = delete;
  BusyGuard& operator=(const BusyGuard&) = delete;
  bool held() const { return held_; }

 private:
  HandleSlot* slot_;
  bool held_;
};

}  // namespace dpmt::engine
