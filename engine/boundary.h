// SPDX-License-Identifier: Apache-2.0
// The C boundary's one way in, shared by engine/c_api.cpp (the model and the ABI) and
// engine/c_api_session.cpp (sessions, preprocessing, self-tests, geometry): every entry point
// passes through entry() (floating-point mode, no exception escapes), and handles are looked up
// in the table (engine/handles.h), never dereferenced. Messages go to the calling thread's
// buffer (engine/status.h), which dpmt_last_error() returns.
#pragma once

#include <cstdint>
#include <exception>
#include <new>

#include "dpmt/dpmt.h"
#include "engine/fp_mode.h"
#include "engine/handles.h"
#include "engine/model.h"
#include "engine/session.h"
#include "engine/status.h"

namespace dpmt::engine::boundary {

// What every C boundary file uses (`using namespace dpmt::engine::boundary` brings them in).
using dpmt::engine::BusyGuard;
using dpmt::engine::Error;
using dpmt::engine::fail_status;
using dpmt::engine::HandleKind;
using dpmt::engine::HandleSlot;
using dpmt::engine::HandleTable;
using dpmt::engine::Model;
using dpmt::engine::Session;
using dpmt::engine::SessionPlan;

// A model in use for the duration of one call: the model slot's busy field counts the calls
// using the model, and dpmt_model_destroy frees it only after swapping that count from 0 to
// kModelDying. So a call that races a destroy either holds the model before destroy looks
// (destroy then fails with DPMT_ERR_STATE) or finds it dying or gone (the call fails): no call
// reads a freed model, and a session create cannot slip in between destroy's check of the live
// sessions and the free.
constexpr int kModelDying = -(1 << 30);

class ModelRef {
 public:
  explicit ModelRef(const dpmt_model* handle) {
    const uintptr_t h = reinterpret_cast<uintptr_t>(handle);
    HandleSlot* slot = HandleTable::find(h, HandleKind::model);
    if (!slot) return;
    int v = slot->busy.load(std::memory_order_acquire);
    do {
      if (v < 0) return;  // being destroyed
    } while (!slot->busy.compare_exchange_weak(v, v + 1, std::memory_order_acq_rel, std::memory_order_acquire));
    // The slot may have been retired and reused between the lookup and the count: check again.
    if (HandleTable::find(h, HandleKind::model) != slot) {
      slot->busy.fetch_sub(1, std::memory_order_acq_rel);
      return;
    }
    slot_ = slot;
    model_ = static_cast<const Model*>(slot->object.load(std::memory_order_acquire));
  }
  ~ModelRef() {
    if (slot_) slot_->busy.fetch_sub(1, std::memory_order_acq_rel);
  }
  ModelRef(const ModelRef&) = delete;
  ModelRef& operator=(const ModelRef&) = delete;
  explicit operator bool() const { return model_ != nullptr; }
  operator const Model*() const { return model_; }
  const Model* operator->() const { return model_; }
  const Model& operator*() const { return *model_; }

 private:
  HandleSlot* slot_ = nullptr;
  const Model* model_ = nullptr;
};


// A live slot of `kind` holding its object, or null (sessions and trackers: the slot is taken
// before the object is stored, so an empty one is not live yet).
inline HandleSlot* live_slot(const void* handle, HandleKind kind) {
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(handle), kind);
  return slot && slot->object.load(std::memory_order_acquire) ? slot : nullptr;
}

template <typename T>
T* object_in(HandleSlot* slot) {
  return static_cast<T*>(slot->object.load(std::memory_order_acquire));
}

inline const char* kind_name(HandleKind kind) {
  return kind == HandleKind::session ? "session" : kind == HandleKind::tracker ? "tracker" : "model";
}

inline dpmt_status handle_error(const void* handle, HandleKind kind) {
  const char* k = kind_name(kind);
  if (!handle) return fail_status(DPMT_ERR_STATE, "%s is null (not created, or destroyed)", k);
  return fail_status(DPMT_ERR_STATE, "not a live %s handle (destroyed already, or not a %s)", k, k);
}

inline dpmt_status busy_error(HandleKind kind) {
  const char* k = kind_name(kind);
  return fail_status(DPMT_ERR_STATE, "the %s is in use by another thread: calls on one %s must not overlap (use one "
                     "%s per thread)", k, k, k);
}

// A session or tracker destroy: takes the handle's object out of the table (the handle and
// every copy of it are dead from here on) and hands it to `release(T*)`. Null, dead and busy
// handles are refused with their messages.
template <typename T, typename H, typename F>
dpmt_status destroy_object(H** handle, HandleKind kind, F&& release) {
  if (!handle || !*handle) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "%s is null", kind_name(kind));
  HandleSlot* slot = live_slot(*handle, kind);
  if (!slot) return handle_error(*handle, kind);
  if (slot->busy.exchange(1, std::memory_order_acquire) != 0) return busy_error(kind);
  T* object = object_in<T>(slot);
  HandleTable::remove(reinterpret_cast<uintptr_t>(*handle));  // clears busy with the slot
  release(object);
  *handle = nullptr;
  return DPMT_OK;
}

// Every C entry point runs its body through here: the engine's floating-point mode for the
// call (the caller's is restored after), and no exception leaves: Error becomes its status and
// message, bad_alloc DPMT_ERR_OUT_OF_MEMORY, anything else DPMT_ERR_INTERNAL.
template <typename F>
dpmt_status entry(F&& f) {
  FpModeGuard fp_mode;
  try {
    return f();
  } catch (const Error& e) {
    return fail_status(e.status, "%s", e.what());
  } catch (const std::bad_alloc&) {
    return fail_status(DPMT_ERR_OUT_OF_MEMORY, "out of memory");
  } catch (const std::exception& e) {
    return fail_status(DPMT_ERR_INTERNAL, "internal error: %s", e.what());
  } catch (...) {
    return fail_status(DPMT_ERR_INTERNAL, "internal error");
  }
}

// A session or tracker entry point: looks up the handle and holds its busy flag for the call,
// then `body(T&)` through entry().
template <typename T, typename F>
dpmt_status with_object(const void* handle, HandleKind kind, F&& body) {
  HandleSlot* slot = live_slot(handle, kind);
  if (!slot) return handle_error(handle, kind);
  BusyGuard busy(slot);
  if (!busy.held()) return busy_error(kind);
  T* object = object_in<T>(slot);
  if (!object) return handle_error(handle, kind);
  return entry([&] { return body(*object); });
}

template <typename F>
dpmt_status with_session(dpmt_session* handle, F&& body) {
  return with_object<Session>(handle, HandleKind::session, body);
}

// A model entry point: holds the model for the call (ModelRef), then `body(const Model&)`
// through entry().
template <typename F>
dpmt_status with_model(const dpmt_model* handle, F&& body) {
  const ModelRef m(handle);
  if (!m) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  return entry([&] { return body(*m); });
}

inline dpmt_status load_into(std::unique_ptr<Model> impl, dpmt_model** out) {
  const uintptr_t h = HandleTable::add(HandleKind::model, impl.get(), nullptr, 0, nullptr);
  if (!h)
    return fail_status(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models and sessions)",
                     DPMT_MAX_HANDLES);
  impl.release();
  *out = reinterpret_cast<dpmt_model*>(h);
  return DPMT_OK;
}

}  // namespace dpmt::engine::boundary
