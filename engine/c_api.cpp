// SPDX-License-Identifier: Apache-2.0
// The C boundary for models and the ABI: status names and messages, the version, the layout
// tables the binding checks, and the model entry points (load, destroy, info, blocks,
// provenance). Sessions, preprocessing, self-tests and geometry: engine/c_api_session.cpp.
// Every entry point passes through engine/boundary.h; no exception leaves this file.
#include <cstddef>
#include <cstdlib>
#include <cstring>
#include <memory>

#include "engine/boundary.h"

using namespace dpmt::engine::boundary;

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

const char* dpmt_last_error(void) { return dpmt::engine::last_message(); }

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
    DPMT_F(dpmt_model_info, training_gap_mm), DPMT_F(dpmt_model_info, correction_window),
    DPMT_F(dpmt_model_info, correction_horizon),
    DPMT_F(dpmt_session_config, window), DPMT_F(dpmt_session_config, horizon),
    DPMT_F(dpmt_session_config, threads), DPMT_F(dpmt_session_config, precision),
    DPMT_F(dpmt_session_config, raw_outputs),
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
    DPMT_F(dpmt_tracker_config, window), DPMT_F(dpmt_tracker_config, threads),
    DPMT_F(dpmt_tracker_config, precision), DPMT_F(dpmt_tracker_config, gate_deg),
    DPMT_F(dpmt_tracker_config, persistence), DPMT_F(dpmt_tracker_config, horizon),
    DPMT_F(dpmt_tracker_config, reference), DPMT_F(dpmt_tracker_config, ramp_deg),
    DPMT_F(dpmt_tracker_config, gate_anchors),
    DPMT_F(dpmt_tracker_result, slice_index), DPMT_F(dpmt_tracker_result, lost),
    DPMT_F(dpmt_tracker_result, estimate), DPMT_F(dpmt_tracker_result, rotation_world),
    DPMT_F(dpmt_tracker_result, brain_centre_mm), DPMT_F(dpmt_tracker_result, slice_centre_mm),
    DPMT_F(dpmt_tracker_result, reference_slice),
    DPMT_F(dpmt_tracker_result, motion_deg), DPMT_F(dpmt_tracker_result, beyond_gate),
    DPMT_F(dpmt_tracker_result, canvas_centre_mm), DPMT_F(dpmt_tracker_result, horizon),
    DPMT_F(dpmt_tracker_result, predictions), DPMT_F(dpmt_tracker_result, gate_motion_deg),
    DPMT_F(dpmt_self_test_result, window), DPMT_F(dpmt_self_test_result, horizon),
    DPMT_F(dpmt_self_test_result, max_abs_error_estimates), DPMT_F(dpmt_self_test_result, max_abs_error_predictions),
    DPMT_F(dpmt_self_test_result, tolerance), DPMT_F(dpmt_self_test_result, passed),
};
#undef DPMT_F
const TypeLayout kTypes[] = {
    {"dpmt_model_info", sizeof(dpmt_model_info)}, {"dpmt_session_config", sizeof(dpmt_session_config)},
    {"dpmt_slice", sizeof(dpmt_slice)},           {"dpmt_result", sizeof(dpmt_result)},
    {"dpmt_block_info", sizeof(dpmt_block_info)}, {"dpmt_self_test_result", sizeof(dpmt_self_test_result)},
    {"dpmt_slice_frame", sizeof(dpmt_slice_frame)}, {"dpmt_stack_layout", sizeof(dpmt_stack_layout)},
    {"dpmt_tracker_config", sizeof(dpmt_tracker_config)}, {"dpmt_tracker_result", sizeof(dpmt_tracker_result)},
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
  if (!out) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "out_model is null");
  *out = nullptr;
  if (!data) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "model data is null");
  if (size == 0) return fail_status(DPMT_ERR_BAD_MODEL, "model buffer is empty (0 bytes)");
  return entry([&] {
    return load_into(Model::load(static_cast<const uint8_t*>(data), size), out);
  });
}

dpmt_status dpmt_model_load_file(const char* path, dpmt_model** out) {
  if (!out) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "out_model is null");
  *out = nullptr;
  if (!path) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "path is null");
  return entry([&] { return load_into(Model::load_file(path), out); });
}

dpmt_status dpmt_model_destroy(dpmt_model** model) {
  if (!model || !*model) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "model is null");
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(*model), HandleKind::model);
  if (!slot) return fail_status(DPMT_ERR_STATE, "not a live model handle (destroyed already, or not a model)");
  int idle = 0;
  if (!slot->busy.compare_exchange_strong(idle, kModelDying, std::memory_order_acq_rel))
    return fail_status(DPMT_ERR_STATE, idle < 0 ? "model is being destroyed by another thread"
                                              : "model is in use by a call on another thread");
  if (HandleTable::find(reinterpret_cast<uintptr_t>(*model), HandleKind::model) != slot) {
    slot->busy.store(0, std::memory_order_release);  // retired and reused meanwhile: not ours
    return fail_status(DPMT_ERR_STATE, "not a live model handle (destroyed already, or not a model)");
  }
  const Model* m = static_cast<const Model*>(slot->object.load(std::memory_order_acquire));
  const int live = m->live_sessions.load();
  if (live > 0) {
    slot->busy.store(0, std::memory_order_release);
    return fail_status(DPMT_ERR_STATE, "model still has %d session(s); destroy them first", live);
  }
  HandleTable::remove(reinterpret_cast<uintptr_t>(*model));  // the next add of the slot clears busy
  delete m;
  *model = nullptr;
  return DPMT_OK;
}

dpmt_status dpmt_model_get_info(const dpmt_model* model, dpmt_model_info* info) {
  return with_model(model, [&](const Model& mm) {
  const Model* m = &mm;
  if (!info) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "info is null");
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
  info->correction_window = m->correction.window;
  info->correction_horizon = m->correction.horizon;
  return DPMT_OK;
  });
}

dpmt_status dpmt_model_weight_bytes(const dpmt_model* model, size_t* bytes) {
  return with_model(model, [&](const Model& m) {
    if (!bytes) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "bytes is null");
    *bytes = m.weight_bytes();
    return DPMT_OK;
  });
}

dpmt_status dpmt_model_get_block(const dpmt_model* model, int index, dpmt_block_info* info) {
  return with_model(model, [&](const Model& mm) {
  const Model* m = &mm;
  if (!info) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "info is null");
  if (index < 0 || index >= int(m->blocks.size()))
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "block index %d out of range [0, %d)", index,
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
  });
}

const char* dpmt_model_block_kernel(const dpmt_model* model, int index) {
  const ModelRef m(model);
  if (!m) {
    fail_status(DPMT_ERR_INVALID_ARGUMENT, "model is null or not a model handle");
    return nullptr;
  }
  if (index < 0 || index >= int(m->blocks.size())) {
    fail_status(DPMT_ERR_INVALID_ARGUMENT, "block index %d out of range [0, %d)", index, int(m->blocks.size()));
    return nullptr;
  }
  return m->blocks[size_t(index)].kernel_name();
}

const char* dpmt_conv_kernel_name(int index) {
  // The table of the instruction set a model loaded now would use (this CPU, DPMT_ISA), then the reference.
  const dpmt::kernels::Isa* isa = dpmt::kernels::select_isa(std::getenv("DPMT_ISA")).isa;
  if (!isa) isa = dpmt::kernels::select_isa(nullptr).isa;
  const int n = isa == &dpmt::kernels::kIsaReference ? 0 : isa->conv_f32_count;
  if (index >= 0 && index < n) return isa->conv_f32[index]->name;
  if (index == n) return dpmt::kernels::kConvReference.name;
  return nullptr;
}

dpmt_status dpmt_model_get_provenance(const dpmt_model* model, const char* key, const char** value) {
  if (!key || !value) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return with_model(model, [&](const Model& m) {
    auto it = m.provenance.find(key);
    if (it == m.provenance.end()) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "no provenance entry '%s'", key);
    *value = it->second.c_str();
    return DPMT_OK;
  });
}

}  // extern "C"
