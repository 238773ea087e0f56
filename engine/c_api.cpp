// The C boundary: handles, status codes, messages. No exception leaves this file.
#include <cmath>
#include <cstddef>
#include <cstdarg>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <new>
#include <type_traits>
#include <vector>

#include "dpmt/dpmt.h"
#include "engine/fp_mode.h"
#include "engine/geometry.h"
#include "engine/handles.h"
#include "engine/model.h"
#include "engine/session.h"

using dpmt::engine::BusyGuard;
using dpmt::engine::Error;
using dpmt::engine::FpModeGuard;
using dpmt::engine::HandleKind;
using dpmt::engine::HandleSlot;
using dpmt::engine::HandleTable;
using dpmt::engine::Model;
using dpmt::engine::Session;
using dpmt::engine::SessionPlan;

namespace {

thread_local char g_error[1024];

dpmt_status set_error(dpmt_status st, const char* fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(g_error, sizeof g_error, fmt, ap);
  va_end(ap);
  return st;
}

// Handles are looked up in the table (engine/handles.h), never dereferenced.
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


HandleSlot* session_slot(const dpmt_session* s) {
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(s), HandleKind::session);
  return slot && slot->object.load(std::memory_order_acquire) ? slot : nullptr;
}

Session* session_in(HandleSlot* slot) { return static_cast<Session*>(slot->object.load(std::memory_order_acquire)); }

dpmt_status session_error(const dpmt_session* s) {
  if (!s) return set_error(DPMT_ERR_STATE, "session is null (not created, or destroyed)");
  return set_error(DPMT_ERR_STATE, "not a live session handle (destroyed already, or not a session)");
}

dpmt_status busy_error() {
  return set_error(DPMT_ERR_STATE, "the session is in use by another thread: calls on one session must not "
                                   "overlap (use one session per thread)");
}

// Looks up a session handle and holds its busy flag for the call: `body(Session&)`.
template <typename F>
dpmt_status with_session(dpmt_session* handle, F&& body) {
  HandleSlot* slot = session_slot(handle);
  if (!slot) return session_error(handle);
  BusyGuard busy(slot);
  if (!busy.held()) return busy_error();
  Session* s = session_in(slot);
  if (!s) return session_error(handle);
  FpModeGuard fp_mode;
  return body(*s);
}

template <typename F>
dpmt_status guarded(F&& f) {
  FpModeGuard fp_mode;
  try {
    return f();
  } catch (const Error& e) {
    return set_error(e.status, "%s", e.what());
  } catch (const std::bad_alloc&) {
    return set_error(DPMT_ERR_OUT_OF_MEMORY, "out of memory");
  } catch (const std::exception& e) {
    return set_error(DPMT_ERR_INTERNAL, "internal error: %s", e.what());
  } catch (...) {
    return set_error(DPMT_ERR_INTERNAL, "internal error");
  }
}

dpmt_status load_into(std::unique_ptr<Model> impl, dpmt_model** out) {
  const uintptr_t h = HandleTable::add(HandleKind::model, impl.get(), nullptr, 0, nullptr);
  if (!h)
    return set_error(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models and sessions)",
                     DPMT_MAX_HANDLES);
  impl.release();
  *out = reinterpret_cast<dpmt_model*>(h);
  return DPMT_OK;
}

}  // namespace

extern "C" {

const char* dpmt_status_name(int s) {
  switch (s) {
    case DPMT_OK: return "DPMT_OK";
    case DPMT_ERR_INVALID_ARGUMENT: return "DPMT_ERR_INVALID_ARGUMENT";
    case DPMT_ERR_IO: return "DPMT_ERR_IO";
    case DPMT_ERR_BAD_MODEL: return "DPMT_ERR_BAD_MODEL";
    case DPMT_ERR_UNSUPPORTED: return "DPMT_ERR_UNSUPPORTED";
    case DPMT_ERR_OUT_OF_MEMORY: return "DPMT_ERR_OUT_OF_MEMORY";
    case DPMT_ERR_BAD_INPUT: return "DPMT_ERR_BAD_INPUT";
    case DPMT_ERR_STATE: return "DPMT_ERR_STATE";
    case DPMT_ERR_SELF_TEST: return "DPMT_ERR_SELF_TEST";
    case DPMT_ERR_INTERNAL: return "DPMT_ERR_INTERNAL";
  }
  return "DPMT_ERR_UNKNOWN";
}

const char* dpmt_last_error(void) { return g_error; }

#define DPMT_STR2(x) #x
#define DPMT_STR(x) DPMT_STR2(x)
const char* dpmt_version(void) {
  return DPMT_STR(DPMT_VERSION_MAJOR) "." DPMT_STR(DPMT_VERSION_MINOR) "." DPMT_STR(DPMT_VERSION_PATCH);
}

}  // extern "C"

namespace {

struct FieldLayout {
  const char* type;
  const char* field;
  size_t offset;
};
struct TypeLayout {
  const char* type;
  size_t size;
};

#define DPMT_F(T, F) {#T, #F, offsetof(T, F)}
const FieldLayout kFields[] = {
    DPMT_F(dpmt_model_info, input_size), DPMT_F(dpmt_model_info, field_of_view_mm),
    DPMT_F(dpmt_model_info, num_blocks), DPMT_F(dpmt_model_info, feature_size),
    DPMT_F(dpmt_model_info, hidden_size), DPMT_F(dpmt_model_info, gate_hard_sigmoid),
    DPMT_F(dpmt_model_info, split_heads), DPMT_F(dpmt_model_info, training_window),
    DPMT_F(dpmt_model_info, num_self_tests), DPMT_F(dpmt_model_info, parameters),
    DPMT_F(dpmt_model_info, conv_macs_per_slice), DPMT_F(dpmt_model_info, encoder_step_macs),
    DPMT_F(dpmt_model_info, decoder_step_macs), DPMT_F(dpmt_model_info, kernels),
    DPMT_F(dpmt_model_info, bf16_available), DPMT_F(dpmt_model_info, centring),
    DPMT_F(dpmt_model_info, decoder_residual), DPMT_F(dpmt_model_info, training_slice_normal),
    DPMT_F(dpmt_model_info, training_gap_mm),
    DPMT_F(dpmt_session_config, window), DPMT_F(dpmt_session_config, horizon),
    DPMT_F(dpmt_session_config, threads), DPMT_F(dpmt_session_config, precision),
    DPMT_F(dpmt_slice, pixels), DPMT_F(dpmt_slice, size_a), DPMT_F(dpmt_slice, size_b),
    DPMT_F(dpmt_slice, stride_a), DPMT_F(dpmt_slice, stride_b), DPMT_F(dpmt_slice, spacing_a_mm),
    DPMT_F(dpmt_slice, spacing_b_mm), DPMT_F(dpmt_slice, mask), DPMT_F(dpmt_slice, mask_stride_a),
    DPMT_F(dpmt_slice, mask_stride_b), DPMT_F(dpmt_slice, centre_a_mm), DPMT_F(dpmt_slice, centre_b_mm),
    DPMT_F(dpmt_result, slice_index), DPMT_F(dpmt_result, window_count), DPMT_F(dpmt_result, estimates),
    DPMT_F(dpmt_result, newest), DPMT_F(dpmt_result, horizon), DPMT_F(dpmt_result, predictions),
    DPMT_F(dpmt_slice_frame, centre_mm), DPMT_F(dpmt_slice_frame, e_u), DPMT_F(dpmt_slice_frame, e_n),
    DPMT_F(dpmt_slice_frame, e_v),
    DPMT_F(dpmt_stack_layout, swap_ij), DPMT_F(dpmt_stack_layout, flip_a), DPMT_F(dpmt_stack_layout, flip_b),
    DPMT_F(dpmt_stack_layout, size_a), DPMT_F(dpmt_stack_layout, size_b), DPMT_F(dpmt_stack_layout, offset),
    DPMT_F(dpmt_stack_layout, stride_a), DPMT_F(dpmt_stack_layout, stride_b),
    DPMT_F(dpmt_stack_layout, spacing_a_mm), DPMT_F(dpmt_stack_layout, spacing_b_mm),
    DPMT_F(dpmt_stack_layout, slice_spacing_mm), DPMT_F(dpmt_stack_layout, slice_step_mm),
    DPMT_F(dpmt_stack_layout, normal_angle_deg), DPMT_F(dpmt_stack_layout, slice0),
};
#undef DPMT_F
const TypeLayout kTypes[] = {
    {"dpmt_model_info", sizeof(dpmt_model_info)}, {"dpmt_session_config", sizeof(dpmt_session_config)},
    {"dpmt_slice", sizeof(dpmt_slice)},           {"dpmt_result", sizeof(dpmt_result)},
    {"dpmt_block_info", sizeof(dpmt_block_info)}, {"dpmt_self_test_result", sizeof(dpmt_self_test_result)},
    {"dpmt_slice_frame", sizeof(dpmt_slice_frame)}, {"dpmt_stack_layout", sizeof(dpmt_stack_layout)},
};

}  // namespace

extern "C" {

size_t dpmt_struct_size(const char* type) {
  if (!type) return 0;
  for (const auto& t : kTypes)
    if (!std::strcmp(t.type, type)) return t.size;
  return 0;
}

ptrdiff_t dpmt_field_offset(const char* type, const char* field) {
  if (!type || !field) return -1;
  for (const auto& f : kFields)
    if (!std::strcmp(f.type, type) && !std::strcmp(f.field, field)) return ptrdiff_t(f.offset);
  return -1;
}

dpmt_status dpmt_model_load_buffer(const void* data, size_t size, dpmt_model** out) {
  if (!out) return set_error(DPMT_ERR_INVALID_ARGUMENT, "out_model is null");
  *out = nullptr;
  if (!data) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model data is null");
  if (size == 0) return set_error(DPMT_ERR_BAD_MODEL, "model buffer is empty (0 bytes)");
  return guarded([&] {
    return load_into(Model::load(static_cast<const uint8_t*>(data), size), out);
  });
}

dpmt_status dpmt_model_load_file(const char* path, dpmt_model** out) {
  if (!out) return set_error(DPMT_ERR_INVALID_ARGUMENT, "out_model is null");
  *out = nullptr;
  if (!path) return set_error(DPMT_ERR_INVALID_ARGUMENT, "path is null");
  return guarded([&] { return load_into(Model::load_file(path), out); });
}

dpmt_status dpmt_model_destroy(dpmt_model** model) {
  if (!model || !*model) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null");
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(*model), HandleKind::model);
  if (!slot) return set_error(DPMT_ERR_STATE, "not a live model handle (destroyed already, or not a model)");
  int idle = 0;
  if (!slot->busy.compare_exchange_strong(idle, kModelDying, std::memory_order_acq_rel))
    return set_error(DPMT_ERR_STATE, idle < 0 ? "model is being destroyed by another thread"
                                              : "model is in use by a call on another thread");
  if (HandleTable::find(reinterpret_cast<uintptr_t>(*model), HandleKind::model) != slot) {
    slot->busy.store(0, std::memory_order_release);  // retired and reused meanwhile: not ours
    return set_error(DPMT_ERR_STATE, "not a live model handle (destroyed already, or not a model)");
  }
  const Model* m = static_cast<const Model*>(slot->object.load(std::memory_order_acquire));
  const int live = m->live_sessions.load();
  if (live > 0) {
    slot->busy.store(0, std::memory_order_release);
    return set_error(DPMT_ERR_STATE, "model still has %d session(s); destroy them first", live);
  }
  HandleTable::remove(reinterpret_cast<uintptr_t>(*model));  // the next add of the slot clears busy
  delete m;
  *model = nullptr;
  return DPMT_OK;
}

dpmt_status dpmt_model_get_info(const dpmt_model* model, dpmt_model_info* info) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!info) return set_error(DPMT_ERR_INVALID_ARGUMENT, "info is null");
  info->input_size = m->input_size;
  info->field_of_view_mm = m->fov_mm;
  info->num_blocks = int(m->blocks.size());
  info->feature_size = m->feature_size;
  info->hidden_size = m->hidden();
  info->gate_hard_sigmoid = m->encoder.gate == dpmt::kernels::Gate::hard_sigmoid;
  info->split_heads = m->enc_heads.split;
  info->training_window = m->training_window;
  info->num_self_tests = int(m->self_tests.size());
  info->parameters = m->parameters;
  info->conv_macs_per_slice = m->conv_macs();
  info->encoder_step_macs = m->encoder_step_macs();
  info->decoder_step_macs = m->decoder_step_macs();
  info->kernels = m->ops->name;
  info->bf16_available = m->bf16;
  info->centring = m->slice_mask_centring ? DPMT_CENTRING_SLICE_MASK : DPMT_CENTRING_BRAIN_CENTRE;
  info->decoder_residual = m->decoder_residual ? 1 : 0;
  info->training_slice_normal = m->training_slice_normal;
  info->training_gap_mm = m->training_gap_mm;
  return DPMT_OK;
}

dpmt_status dpmt_model_get_block(const dpmt_model* model, int index, dpmt_block_info* info) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!info) return set_error(DPMT_ERR_INVALID_ARGUMENT, "info is null");
  if (index < 0 || index >= int(m->blocks.size()))
    return set_error(DPMT_ERR_INVALID_ARGUMENT, "block index %d out of range [0, %d)", index,
                     int(m->blocks.size()));
  const auto& b = m->blocks[size_t(index)];
  info->kernel = b.shape.kernel;
  info->stride = b.shape.stride;
  info->pad_top = b.shape.pad_top;
  info->pad_bottom = b.pad_bottom;
  info->pad_left = b.shape.pad_left;
  info->pad_right = b.pad_right;
  info->in_channels = b.shape.in_channels;
  info->out_channels = b.shape.out_channels;
  info->in_size = b.shape.in_h;
  info->conv_size = b.shape.out_h;
  info->out_size = b.out_h;
  info->pool = b.pool;
  info->bn_epsilon = b.bn_epsilon;
  info->macs = b.macs();
  return DPMT_OK;
}

const char* dpmt_model_block_kernel(const dpmt_model* model, int index) {
  const ModelRef m(model);
  if (!m) {
    set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
    return nullptr;
  }
  if (index < 0 || index >= int(m->blocks.size())) {
    set_error(DPMT_ERR_INVALID_ARGUMENT, "block index %d out of range [0, %d)", index, int(m->blocks.size()));
    return nullptr;
  }
  return m->blocks[size_t(index)].kernel_name();
}

const char* dpmt_conv_kernel_name(int index) {
  // The table of the instruction set a model loaded now would use (this CPU, DPMT_ISA), then the reference.
  const dpmt::kernels::Isa* isa = dpmt::kernels::select_isa(std::getenv("DPMT_ISA"));
  if (!isa) isa = dpmt::kernels::select_isa(nullptr);
  const int n = isa == &dpmt::kernels::kIsaReference ? 0 : isa->conv_f32_count;
  if (index >= 0 && index < n) return isa->conv_f32[index]->name;
  if (index == n) return dpmt::kernels::kConvReference.name;
  return nullptr;
}

dpmt_status dpmt_model_get_provenance(const dpmt_model* model, const char* key, const char** value) {
  const ModelRef m(model);
  if (!m || !key || !value) return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  auto it = m->provenance.find(key);
  if (it == m->provenance.end())
    return set_error(DPMT_ERR_INVALID_ARGUMENT, "no provenance entry '%s'", key);
  *value = it->second.c_str();
  return DPMT_OK;
}

dpmt_status dpmt_session_memory_size(const dpmt_model* model, const dpmt_session_config* config,
                                     size_t* bytes, size_t* alignment) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!config || !bytes) return set_error(DPMT_ERR_INVALID_ARGUMENT, "config or bytes is null");
  return guarded([&] {
    SessionPlan p = dpmt::engine::plan_session(*m, config->window, config->horizon, config->threads, config->precision);
    *bytes = p.total_bytes;
    if (alignment) *alignment = dpmt::engine::kArenaAlignment;
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_create(const dpmt_model* model, const dpmt_session_config* config,
                                void* memory, size_t memory_size, dpmt_session** out) {
  if (!out) return set_error(DPMT_ERR_INVALID_ARGUMENT, "out session is null");
  *out = nullptr;
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!config) return set_error(DPMT_ERR_INVALID_ARGUMENT, "config is null");
  return guarded([&]() -> dpmt_status {
    SessionPlan p = dpmt::engine::plan_session(*m, config->window, config->horizon, config->threads, config->precision);
    void* owned = nullptr;
    if (memory) {
      if (memory_size < p.total_bytes)
        return set_error(DPMT_ERR_INVALID_ARGUMENT, "session memory is %zu bytes, needs %zu",
                         memory_size, p.total_bytes);
      if (reinterpret_cast<uintptr_t>(memory) % dpmt::engine::kArenaAlignment)
        return set_error(DPMT_ERR_INVALID_ARGUMENT, "session memory must be %zu-byte aligned",
                         dpmt::engine::kArenaAlignment);
    } else {
      owned = Session::allocate(p);
      if (!owned) return set_error(DPMT_ERR_OUT_OF_MEMORY, "cannot allocate %zu bytes", p.total_bytes);
      memory = owned;
    }
    // The slot is taken (with no object yet) before anything is written into the memory, so
    // memory that a live session occupies is refused before it is touched.
    bool overlap = false;
    const uintptr_t h = HandleTable::add(HandleKind::session, nullptr, memory, p.total_bytes, &overlap);
    if (!h) {
      std::free(owned);
      if (overlap)
        return set_error(DPMT_ERR_INVALID_ARGUMENT, "session memory %p (%zu bytes) overlaps the memory of a "
                         "live session", memory, p.total_bytes);
      return set_error(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models and sessions)",
                       DPMT_MAX_HANDLES);
    }
    Session* s = nullptr;
    try {
      s = Session::create(*m, p, memory, owned);
    } catch (...) {
      HandleTable::remove(h);
      std::free(owned);
      throw;
    }
    m->live_sessions.fetch_add(1);
    HandleTable::find(h, HandleKind::session)->object.store(s, std::memory_order_release);
    *out = reinterpret_cast<dpmt_session*>(h);
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_destroy(dpmt_session** session) {
  if (!session || !*session) return set_error(DPMT_ERR_INVALID_ARGUMENT, "session is null");
  HandleSlot* slot = session_slot(*session);
  if (!slot) return session_error(*session);
  if (slot->busy.exchange(1, std::memory_order_acquire) != 0) return busy_error();
  Session* s = session_in(slot);
  HandleTable::remove(reinterpret_cast<uintptr_t>(*session));  // clears busy with the slot
  s->model->live_sessions.fetch_sub(1);
  static_assert(std::is_trivially_destructible<Session>::value, "Session must stay trivial");
  s->destroy();  // frees the arena when the library allocated it
  *session = nullptr;
  return DPMT_OK;
}

dpmt_status dpmt_session_reset(dpmt_session* session) {
  return with_session(session, [](Session& s) {
    s.reset();
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_push(dpmt_session* session, const dpmt_slice* slice, dpmt_result* result) {
  return with_session(session, [&](Session& s) {
    if (!slice) return set_error(DPMT_ERR_INVALID_ARGUMENT, "slice is null");
    return s.push_slice(*slice, result, g_error, sizeof g_error);
  });
}

dpmt_status dpmt_session_push_lost(dpmt_session* session, dpmt_result* result) {
  return with_session(session, [&](Session& s) {
    const dpmt_status st = s.push_canvas(nullptr, s.plan.horizon, result);
    const float centre[2] = {0.f, 0.f};
    if (st == DPMT_OK) s.note_newest(centre, true);
    return st;
  });
}

dpmt_status dpmt_session_newest_canvas(dpmt_session* session, float centre_mm[2], int* is_lost) {
  if (!centre_mm) return set_error(DPMT_ERR_INVALID_ARGUMENT, "centre_mm is null");
  return with_session(session, [&](Session& s) {
    if (!s.newest_known)
      return set_error(DPMT_ERR_STATE, s.pushed ? "the window was filled by dpmt_session_run_window (preprocessed "
                                                  "input): there is no canvas centre" : "no slice pushed yet");
    centre_mm[0] = s.newest_centre[0];
    centre_mm[1] = s.newest_centre[1];
    if (is_lost) *is_lost = s.newest_lost;
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_advance(dpmt_session* session) {
  return with_session(session, [](Session& s) {
    s.advance_prefix();
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_run_window(dpmt_session* session, const float* slices, int n, int horizon,
                                    float* estimates, float* predictions) {
  return with_session(session, [&](Session& s) {
    return s.run_window(slices, n, horizon, estimates, predictions, g_error, sizeof g_error);
  });
}

}  // extern "C"

extern "C" {

dpmt_status dpmt_model_preprocess(const dpmt_model* model, const dpmt_slice* slice, float* canvas,
                                  int* is_lost) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!slice || !canvas) return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  bool lost = false;
  FpModeGuard fp_mode;
  const dpmt_status st = dpmt::engine::preprocess_slice(*m, *slice, canvas, &lost, g_error, sizeof g_error);
  if (is_lost) *is_lost = lost;
  return st;
}

dpmt_status dpmt_model_run_self_test(const dpmt_model* model, int index, dpmt_self_test_result* res) {
  return dpmt_model_run_self_test_precision(model, index, DPMT_PRECISION_FP32, res);
}

dpmt_status dpmt_model_run_self_test_precision(const dpmt_model* model, int index, int precision,
                                               dpmt_self_test_result* res) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!res) return set_error(DPMT_ERR_INVALID_ARGUMENT, "result is null");
  if (index < 0 || index >= int(m->self_tests.size()))
    return set_error(DPMT_ERR_INVALID_ARGUMENT, "self-test %d out of range [0, %d)", index,
                     int(m->self_tests.size()));
  return guarded([&] {
    *res = dpmt::engine::run_self_test(*m, index, precision);
    return res->passed ? DPMT_OK
                       : set_error(DPMT_ERR_SELF_TEST, "self-test %d: max error %g / %g above tolerance %g", index,
                                   double(res->max_abs_error_estimates), double(res->max_abs_error_predictions),
                                   double(res->tolerance));
  });
}

}  // extern "C"

extern "C" {

dpmt_status dpmt_stack_layout_from_affine(const dpmt_model* model, const double affine[16], int world_frame,
                                          int size_i, int size_j, dpmt_stack_layout* layout) {
  const ModelRef m(model);
  if (!m) return set_error(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
  if (!affine || !layout) return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return dpmt::engine::stack_layout(m->training_slice_normal, world_frame, affine, size_i, size_j, layout, g_error,
                                    sizeof g_error);
}

dpmt_status dpmt_pose_to_world(const dpmt_slice_frame* frame, const float canvas_centre_mm[2], const float pose[4],
                               double rotation_world[3], double brain_centre_mm[3]) {
  if (!frame || !canvas_centre_mm || !pose) return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return dpmt::engine::pose_to_world(*frame, canvas_centre_mm, pose, rotation_world, brain_centre_mm, g_error,
                                     sizeof g_error);
}

dpmt_status dpmt_prescribe(const dpmt_slice_frame* planned, const double reference_rotation_world[3],
                           const double predicted_rotation_world[3], const double brain_centre_mm[3],
                           dpmt_slice_frame* excite) {
  if (!planned || !reference_rotation_world || !predicted_rotation_world || !brain_centre_mm || !excite)
    return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return dpmt::engine::prescribe(*planned, reference_rotation_world, predicted_rotation_world, brain_centre_mm,
                                 excite, g_error, sizeof g_error);
}

dpmt_status dpmt_slice_to_reference(const double reference_rotation_world[3], const double slice_rotation_world[3],
                                    const double brain_centre_mm[3], double rotation[9], double translation_mm[3]) {
  if (!reference_rotation_world || !slice_rotation_world || !brain_centre_mm || !rotation || !translation_mm)
    return set_error(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return dpmt::engine::slice_to_reference(reference_rotation_world, slice_rotation_world, brain_centre_mm, rotation,
                                          translation_mm, g_error, sizeof g_error);
}

}  // extern "C"
