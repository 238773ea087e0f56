// SPDX-License-Identifier: Apache-2.0
// The stages of a push, one call each, on a session built below the C API: the engine's
// explicitly internal interface for the per-stage benchmarks (bench/bench_engine.cpp). Not part
// of the public API; nothing else uses it.
#pragma once

#include "engine/fp_mode.h"
#include "engine/model.h"

namespace dpmt::engine {

struct Session;

class StageSession {
 public:
  // A session of (window, horizon, threads, precision) whose window is full (lost slices), so
  // every stage runs on a full window. Throws Error or bad_alloc.
  StageSession(const Model& model, int window, int horizon, int threads, int precision);
  ~StageSession();
  StageSession(const StageSession&) = delete;
  StageSession& operator=(const StageSession&) = delete;

  bool bf16() const;
  // Conv block `bi` and its pool as the spatial encoder runs it (fused where its kernel fuses it).
  void conv_block(int bi);
  // Every conv block, pool and the input projection of the canvas into ring slot 0.
  void spatial_encoder();
  // One encoder LSTM step on slot 0 (recurrent product and gates).
  void encoder_step();
  // The encoder's pose heads on the encoder state.
  void heads(float out[4]);
  // `horizon` decoder steps with their heads.
  void decoder(int horizon);
  // The rest of a push and the host's prefix advance, leaving the caches as a real push finds
  // them; skips the spatial encoder and/or the decoder (the stage measured next).
  void rest_of_push(bool skip_spatial_encoder, bool skip_decoder);

 private:
  FpModeGuard fp_mode_;  // the stages run below the C API, which would set it once per call
  Session* s_ = nullptr;
};

}  // namespace dpmt::engine
