// SPDX-License-Identifier: Apache-2.0
/* Example scanner-host program embedding dpmt through its C API only.
 *
 *   dpmt_example_host MODEL.dpmt [slices]
 *
 * The host owns all memory: it asks the engine how much a session needs, provides one aligned
 * block, then pushes one slice per acquisition and, while "waiting" for the next slice,
 * advances the window's prefix so the next push only does the critical-path work. Slices here
 * are synthetic (a moving bright ellipse); a real host passes its reconstructed slice.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dpmt/dpmt.h"

static int fail(const char* what, dpmt_status st) {
  fprintf(stderr, "host: %s failed: %s (%s)\n", what, dpmt_last_error(), dpmt_status_name(st));
  return 1;
}

/* A moving bright ellipse, pixel (a, b) at a + b * S (NIfTI-style layout). */
static void draw_slice(float* pixels, int S, int t) {
  const double cx = 0.15 * sin(0.4 * t), cy = 0.1 * cos(0.3 * t);
  for (int a = 0; a < S; ++a) {
    for (int b = 0; b < S; ++b) {
      const double u = (a + 0.5) / S - 0.5 - cx, v = (b + 0.5) / S - 0.5 - cy;
      pixels[(size_t)b * (size_t)S + (size_t)a] = (u * u / 0.09 + v * v / 0.04 < 1.0) ? 100.f + (float)(a % 7) : 0.f;
    }
  }
}

/* The steering loop: the tracker owns a session, the reference pose and the policy. The plan:
 * coronal planes 5 mm apart (world RAS: e_u = x, e_n = y, e_v = z). */
static int steer(dpmt_model* model, float* pixels, int S, float spacing, int n_slices) {
  dpmt_tracker* tracker = NULL;
  dpmt_status st = dpmt_tracker_create(model, NULL, &tracker); /* NULL: dpmt_tracker_default_config() */
  if (st != DPMT_OK) return fail("create tracker", st);
  for (int t = 0; t < n_slices; ++t) {
    const dpmt_slice_frame planned = {{0.0, 5.0 * t, 0.0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    dpmt_slice_frame excite = planned;
    int steered = 0;
    if (t > 0 && (st = dpmt_tracker_next_plane(tracker, &planned, &excite, &steered)) != DPMT_OK)
      return fail("next plane", st);
    draw_slice(pixels, S, t); /* ... the scanner acquires slice t on `excite` ... */
    dpmt_slice slice = {pixels, S, S, 1, S, spacing, spacing, NULL, 0, 0, 0.f, 0.f};
    dpmt_tracker_result r;
    if ((st = dpmt_tracker_push(tracker, &slice, &excite, &r)) != DPMT_OK) return fail("tracker push", st);
    printf("steer t=%2d %s plane normal [%+.3f %+.3f %+.3f] motion since reference %5.1f deg\n", t,
           steered ? "steered" : "planned", excite.e_n[0], excite.e_n[1], excite.e_n[2], r.motion_deg);
  }
  return dpmt_tracker_destroy(&tracker) == DPMT_OK ? 0 : fail("destroy tracker", st);
}

int main(int argc, char** argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s MODEL.dpmt [slices]\n", argv[0]);
    return 2;
  }
  const int n_slices = argc > 2 ? atoi(argv[2]) : 15;
  dpmt_model* model = NULL;
  dpmt_status st = dpmt_model_load_file(argv[1], &model);
  if (st != DPMT_OK) return fail("load model", st);
  dpmt_model_info info;
  dpmt_model_get_info(model, &info);

  dpmt_session_config cfg = {info.training_window, 5, 1, DPMT_PRECISION_FP32, 0};
  size_t bytes = 0, align = 0;
  st = dpmt_session_memory_size(model, &cfg, &bytes, &align);
  if (st != DPMT_OK) return fail("memory size", st);
  void* arena = aligned_alloc(align, (bytes + align - 1) / align * align);
  if (!arena) return 1;
  dpmt_session* session = NULL;
  st = dpmt_session_create(model, &cfg, arena, bytes, &session);
  if (st != DPMT_OK) return fail("create session", st);
  printf("session: window %d, horizon %d, %zu bytes of host memory\n", cfg.window, cfg.horizon, bytes);

  /* Slices at twice the model's resolution, to show the engine resampling them. */
  const int S = info.input_size * 2;
  const float spacing = info.field_of_view_mm / (float)S;
  float* pixels = (float*)malloc(sizeof(float) * (size_t)S * (size_t)S);
  for (int t = 0; t < n_slices; ++t) {
    draw_slice(pixels, S, t);
    dpmt_slice slice = {pixels, S, S, 1, S, spacing, spacing, NULL, 0, 0, 0.f, 0.f};
    dpmt_result r;
    st = (t == 6) ? dpmt_session_push_lost(session, &r) : dpmt_session_push(session, &slice, &r);
    if (st != DPMT_OK) return fail("push", st);
    printf("t=%2d window=%2d newest [%+.3f %+.3f %+.3f %6.2f] next [%+.3f %+.3f %+.3f %6.2f]\n",
           (int)r.slice_index, r.window_count, r.newest[0], r.newest[1], r.newest[2], r.newest[3],
           r.predictions[0], r.predictions[1], r.predictions[2], r.predictions[3]);
    st = dpmt_session_advance(session); /* idle time between slices */
    if (st != DPMT_OK) return fail("advance", st);
  }

  /* Bad input is a status, not a crash. */
  pixels[10] = NAN;
  dpmt_slice bad = {pixels, S, S, 1, S, spacing, spacing, NULL, 0, 0, 0.f, 0.f};
  dpmt_result r;
  st = dpmt_session_push(session, &bad, &r);
  printf("push with a NaN pixel -> %s: %s\n", dpmt_status_name(st), dpmt_last_error());
  if (st != DPMT_ERR_BAD_INPUT) return 1;

  dpmt_session_destroy(&session);
  if (steer(model, pixels, S, spacing, n_slices) != 0) return 1;
  free(pixels);
  free(arena);
  if (dpmt_model_destroy(&model) != DPMT_OK) return 1;
  printf("ok\n");
  return 0;
}
