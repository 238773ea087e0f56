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


inline HandleSlot* session_slot(const dpmt_session* s) {
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(s), HandleKind::session);
  return slot && slot->object.load(std::memory_order_acquire) ? slot : nullptr;
}

inline Session* session_in(HandleSlot* slot) { return static_cast<Session*>(slot->object.load(std::memory_order_acquire)); }

inline dpmt_status session_error(const dpmt_session* s) {
  if (!s) return fail_status(DPMT_ERR_STATE, "session is null (not created, or destroyed)");
  return fail_status(DPMT_ERR_STATE, "not a live session handle (destroyed already, or not a session)");
}

inline dpmt_status busy_error() {
  return fail_status(DPMT_ERR_STATE, "the session is in use by another thread: calls on one session must not "
                                   "overlap (use one session per thread)");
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

// A session entry point: looks up the handle and holds its busy flag for the call, then
// `body(Session&)` through entry().
template <typename F>
dpmt_status with_session(dpmt_session* handle, F&& body) {
  HandleSlot* slot = session_slot(handle);
  if (!slot) return session_error(handle);
  BusyGuard busy(slot);
  if (!busy.held()) return busy_error();
  Session* s = session_in(slot);
  if (!s) return session_error(handle);
  return entry([&] { return body(*s); });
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
