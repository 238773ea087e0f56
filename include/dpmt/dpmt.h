// SPDX-License-Identifier: Apache-2.0
/* dpmt: deep predictive motion tracking engine, public C API.
 *
 * Life cycle: load a model (verified) -> ask how much memory a session needs for a window W
 * and a horizon m -> create the session over that memory (or let it allocate once) -> push
 * slices -> destroy. Only create allocates; push never does. Every call returns a status;
 * on failure dpmt_last_error() gives a message for the calling thread. No C++ exception
 * crosses this interface.
 *
 * Units: rotation as angle-axis (rx, ry, rz) in radians; slice position z: the offset of the
 * slice plane from the brain centre along the slice normal, in mm (docs/DESIGN.md section 2;
 * before 0.3.0 it was published plus 64). A pose is 4 floats [rx, ry, rz, z].
 */
#ifndef DPMT_DPMT_H
#define DPMT_DPMT_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#if defined(_WIN32)
#define DPMT_API __declspec(dllexport)
#else
#define DPMT_API __attribute__((visibility("default")))
#endif

/* The version, defined here only: CMake's project version and dpmt_version() are read from
 * these three lines. */
#define DPMT_VERSION_MAJOR 0
#define DPMT_VERSION_MINOR 4
#define DPMT_VERSION_PATCH 2
#define DPMT_POSE_SIZE 4
/* Ranges of dpmt_session_config (the engine refuses values outside them). */
#define DPMT_MAX_WINDOW 4096
#define DPMT_MAX_HORIZON 1024
#define DPMT_MAX_THREADS 64
/* Pixel spacing accepted by a push, in mm: [DPMT_MIN_SPACING_MM, DPMT_MAX_SPACING_MM). */
#define DPMT_MIN_SPACING_MM 0.001f
#define DPMT_MAX_SPACING_MM 1000.0f
/* Slice sizes accepted by a push and by the geometry calls: 1..DPMT_MAX_SLICE_SIZE per axis. */
#define DPMT_MAX_SLICE_SIZE 8192
/* Live models and sessions at one time (all handles of the process). */
#define DPMT_MAX_HANDLES 4096

typedef enum dpmt_status {
  DPMT_OK = 0,
  DPMT_ERR_INVALID_ARGUMENT = 1, /* null pointer, size out of range, bad option */
  DPMT_ERR_IO = 2,               /* file cannot be opened or read */
  DPMT_ERR_BAD_MODEL = 3,        /* corrupt, truncated, foreign or inconsistent model file */
  DPMT_ERR_UNSUPPORTED = 4,      /* valid file, but this engine cannot run it */
  DPMT_ERR_OUT_OF_MEMORY = 5,
  DPMT_ERR_BAD_INPUT = 6,        /* non-finite pixels, wrong slice size */
  DPMT_ERR_STATE = 7,            /* call out of order (e.g. destroyed handle, model in use) */
  DPMT_ERR_SELF_TEST = 8,        /* self-test error above tolerance */
  DPMT_ERR_INTERNAL = 9
} dpmt_status;

/* Handles. A handle is an opaque value, not the address of the object: every call looks it up
 * in a table of slots with generation counters, so a destroyed handle, any copy of it, a
 * handle of the other kind or a made-up value gives DPMT_ERR_STATE without touching freed
 * memory (destroy and the model queries give DPMT_ERR_INVALID_ARGUMENT for NULL). At most DPMT_MAX_HANDLES
 * are live at once. */
typedef struct dpmt_model dpmt_model;     /* read-only once loaded; shared by sessions and threads */
/* One tracked acquisition. Calls on one session must not overlap: a call made while another
 * thread is inside a call on the same session returns DPMT_ERR_STATE (it does not wait). */
typedef struct dpmt_session dpmt_session;

/* Every call runs with round-to-nearest and flush-to-zero set for its own duration and restores
 * the caller's floating-point control state afterwards, so results do not depend on the
 * caller's rounding mode. */

/* Name of a status code ("DPMT_ERR_BAD_MODEL"); "DPMT_ERR_UNKNOWN" for any other value.
 * Takes an int so that any value may be passed. Never NULL. */
DPMT_API const char* dpmt_status_name(int status);
/* Message of the last failed call on this thread ("" if none). Valid until the next call. */
DPMT_API const char* dpmt_last_error(void);
DPMT_API const char* dpmt_version(void);
/* The layout of the public structs as this library was compiled, for bindings in other
 * languages to check their copies against (the Python package does at import):
 * dpmt_struct_size("dpmt_slice") is sizeof(dpmt_slice), dpmt_field_offset("dpmt_slice",
 * "mask") is offsetof(dpmt_slice, mask). 0 / -1 for an unknown name. */
DPMT_API size_t dpmt_struct_size(const char* struct_name);
DPMT_API ptrdiff_t dpmt_field_offset(const char* struct_name, const char* field_name);

/* ------------------------------------------------------------------ model */
DPMT_API dpmt_status dpmt_model_load_file(const char* path, dpmt_model** out_model);
DPMT_API dpmt_status dpmt_model_load_buffer(const void* data, size_t size, dpmt_model** out_model);
/* Fails with DPMT_ERR_STATE while sessions of this model exist. Sets *model to NULL. */
DPMT_API dpmt_status dpmt_model_destroy(dpmt_model** model);

typedef struct dpmt_model_info {
  int input_size;        /* S: network input is S x S */
  float field_of_view_mm;
  int num_blocks;
  int feature_size;
  int hidden_size;
  int gate_hard_sigmoid; /* 1 if the LSTM gates use hard_sigmoid */
  int split_heads;       /* 1 for the split-head variant */
  int training_window;
  int num_self_tests;
  int64_t parameters;
  int64_t conv_macs_per_slice;
  int64_t encoder_step_macs; /* one LSTM step + estimation heads */
  int64_t decoder_step_macs; /* one decoder LSTM step + prediction heads */
  const char* kernels;       /* the instruction set in use: "avx512", "avx2", "neon" or "reference" (DPMT_ISA caps it) */
  int bf16_available;        /* 1 if sessions may use DPMT_PRECISION_BF16 (AVX512-BF16, not capped by DPMT_ISA=avx512) */
  /* Canvas centring the model was trained for (see dpmt_slice): DPMT_CENTRING_SLICE_MASK
   * models need every slice's brain mask, DPMT_CENTRING_BRAIN_CENTRE models a known centre. */
  int centring;
  int decoder_residual;      /* 1 if each prediction is the previous pose plus an increment */
  int training_slice_normal; /* dpmt_slice_normal of the training slices */
  float training_gap_mm;     /* offset between consecutive training acquisitions, mm */
  /* The output correction the file carries (linear maps, fitted on validation acquisitions,
   * from the network's estimates and predictions of a window to better rotations: each
   * estimate from the window's others, each prediction from the estimates and the predictions
   * before it; docs/DESIGN.md): it applies to windows of 1..correction_window slices and
   * predictions 0..correction_horizon-1. 0, 0: none. */
  int correction_window;
  int correction_horizon;
} dpmt_model_info;

/* Slice orientations, by their world frame (RAS+, x right, y anterior, z superior): coronal
 * slices have the canvas axes e_u = +x, e_v = +z and the normal +y; axial e_u = +x, e_v = +y;
 * sagittal e_u = +y, e_v = +z. */
typedef enum dpmt_slice_normal {
  DPMT_SLICE_NORMAL_CORONAL = 0,
  DPMT_SLICE_NORMAL_AXIAL = 1,
  DPMT_SLICE_NORMAL_SAGITTAL = 2
} dpmt_slice_normal;

typedef enum dpmt_centring {
  DPMT_CENTRING_BRAIN_CENTRE = 0,
  DPMT_CENTRING_SLICE_MASK = 1
} dpmt_centring;
DPMT_API dpmt_status dpmt_model_get_info(const dpmt_model* model, dpmt_model_info* info);
/* Bytes the model's weights occupy in every form it keeps (fp32, packed for this CPU's kernels,
 * and the stored forms of the reduced precisions), shared by all its sessions: with
 * dpmt_session_memory_size, what a host budgets. */
DPMT_API dpmt_status dpmt_model_weight_bytes(const dpmt_model* model, size_t* bytes);

typedef struct dpmt_block_info {
  int kernel, stride;
  int pad_top, pad_bottom, pad_left, pad_right;
  int in_channels, out_channels;
  int in_size;   /* input height = width */
  int conv_size; /* conv output size before pooling */
  int out_size;  /* after the optional pool */
  int pool;
  float bn_epsilon;
  int64_t macs;
} dpmt_block_info;
DPMT_API dpmt_status dpmt_model_get_block(const dpmt_model* model, int index, dpmt_block_info* info);
/* The convolution kernel this machine runs for block `index`: one of dpmt_conv_kernel_name's
 * names ("winograd", "winograd-cv", "direct", "channel-major", "pixel-tiles", "reference"),
 * with "-phase" appended for a strided block run over its input's phase split
 * ("direct-phase"). Static string; NULL (and an error) for a bad index. */
DPMT_API const char* dpmt_model_block_kernel(const dpmt_model* model, int index);
/* The convolution kernels of the instruction set a model loaded now would use (the best this
 * CPU runs, at most DPMT_ISA), best first: index 0, 1, ... names the kernel that a block runs
 * when it is the first that suits the block's shape; the last one "reference" (the plain scalar
 * kernel, run by the reference set or with DPMT_KERNELS=reference); NULL past the last. The
 * sets: "avx512" (winograd, winograd-cv, direct, channel-major, pixel-tiles), "avx2" on x86-64
 * and "neon" on aarch64 (direct, channel-major, pixel-tiles), "reference". Static strings. */
DPMT_API const char* dpmt_conv_kernel_name(int index);

/* Provenance strings ("converter_version", "source_file", "source_sha256",
 * "training_config", "created_utc", "notes"); pointer valid while the model lives. */
DPMT_API dpmt_status dpmt_model_get_provenance(const dpmt_model* model, const char* key,
                                               const char** value);

typedef struct dpmt_self_test_result {
  int window, horizon;
  float max_abs_error_estimates;
  float max_abs_error_predictions;
  float tolerance;
  int passed;
} dpmt_self_test_result;
/* Runs embedded self-test `index` (allocates a temporary session). */
DPMT_API dpmt_status dpmt_model_run_self_test(const dpmt_model* model, int index,
                                              dpmt_self_test_result* result);
/* The same in a session of `precision` (a dpmt_precision), held to that precision's tolerance:
 * the file's for fp32; at least 0.01 for DPMT_PRECISION_BF16_WEIGHTS, 0.02 for
 * DPMT_PRECISION_INT8_WEIGHTS and 0.1 for DPMT_PRECISION_BF16 (radians and mm: the recorded
 * outputs are PyTorch's fp32).
 * DPMT_ERR_UNSUPPORTED for a precision this CPU cannot run. */
DPMT_API dpmt_status dpmt_model_run_self_test_precision(const dpmt_model* model, int index, int precision,
                                                        dpmt_self_test_result* result);

/* ------------------------------------------------------------------ session */
typedef enum dpmt_precision {
  DPMT_PRECISION_FP32 = 0,
  /* bf16 weights and activations in the convolutions and large matrix-vector products, fp32
   * accumulation and state (needs AVX512-BF16; DPMT_ERR_UNSUPPORTED otherwise). */
  DPMT_PRECISION_BF16 = 1,
  /* The LSTM and head matrices stored as bf16 (round to nearest even) and widened to fp32 in
   * registers; convolutions and every sum in fp32. Any CPU (no AVX512-BF16 needed): half the
   * bytes a push reads from the matrices, so faster where the stream is memory bound; results
   * within the model's own bf16 rounding of fp32 (`dpmt verify --precision bf16w`). */
  DPMT_PRECISION_BF16_WEIGHTS = 2,
  /* The decoder's matrices stored as int8 with one fp32 scale per row (max |w| / 127, round to
   * nearest), multiplied with the vector quantised to int16 and summed exactly in int32 (AVX512-
   * VNNI where the CPU has it), the same bits on every instruction set; the encoder's matrices
   * bf16-stored as in BF16_WEIGHTS; convolutions fp32. Any CPU: a quarter of the bytes fp32 reads
   * for the decoder, whose matrices of the paper configuration then fit the cores' L2; results
   * within the model's own int8 rounding (`dpmt verify --precision int8w`). */
  DPMT_PRECISION_INT8_WEIGHTS = 3
} dpmt_precision;

typedef struct dpmt_session_config {
  int window;    /* W: slices kept (1..DPMT_MAX_WINDOW); 0 = the model's training window */
  int horizon;   /* m: predictions per push (0..DPMT_MAX_HORIZON) */
  int threads;   /* threads for one push (0..DPMT_MAX_THREADS); 0 or 1 = the calling thread only. More start
                    spin-waiting workers at create, each keeping a core busy. */
  int precision; /* dpmt_precision; 0 = fp32 */
  /* 0: estimates and predictions through the model's output correction, when its file has one
   * (see dpmt_model_info.correction_window); 1: the network's own outputs (what the PyTorch
   * reference model computes, for cross-checks). */
  int raw_outputs;
} dpmt_session_config;

/* Bytes and alignment of the memory a session needs (including the session itself). */
DPMT_API dpmt_status dpmt_session_memory_size(const dpmt_model* model,
                                              const dpmt_session_config* config,
                                              size_t* bytes, size_t* alignment);
/* memory == NULL: the session allocates `bytes` once. Otherwise memory must be aligned and at
 * least dpmt_session_memory_size() bytes; it must outlive the session, and memory that a live
 * session occupies is refused (DPMT_ERR_INVALID_ARGUMENT). */
DPMT_API dpmt_status dpmt_session_create(const dpmt_model* model, const dpmt_session_config* config,
                                         void* memory, size_t memory_size, dpmt_session** out);
/* Sets *session to NULL. */
DPMT_API dpmt_status dpmt_session_destroy(dpmt_session** session);
/* Forgets all slices; the next push starts a new window. */
DPMT_API dpmt_status dpmt_session_reset(dpmt_session* session);

/* One acquired slice. Pixel (a, b) is pixels[a * stride_a + b * stride_b] (in floats): for a
 * NIfTI slice data[a, b] use stride_a = 1, stride_b = size_a. Pixel (a, b) lies at in-plane
 * offsets ((a + 0.5 - size_a / 2) * spacing_a_mm, (b + 0.5 - size_b / 2) * spacing_b_mm) from
 * the slice's centre. The engine centres the model's canvas (128 mm, S x S) on
 *   - DPMT_CENTRING_SLICE_MASK models: the centroid of the slice's brain mask (`mask`, required;
 *     nonzero = brain), and zeroes the pixels outside the mask. An empty mask is a lost slice.
 *   - DPMT_CENTRING_BRAIN_CENTRE models: the projection of the brain centre, at offsets
 *     (centre_a_mm, centre_b_mm) from the slice's centre (0, 0 = the slice is centred on it);
 *     `mask` must be NULL.
 * It then resamples onto the canvas (bilinear; when the pixels are finer than the canvas's,
 * each canvas pixel is the mean of k_a x k_b bilinear samples spread over its footprint,
 * k = ceil(canvas pixel / slice pixel) up to 16, a box prefilter against aliasing) and whitens it. An
 * all-zero slice is a lost slice. Zero-initialise the struct: fields may be added at the end. */
typedef struct dpmt_slice {
  const float* pixels;                 /* float-aligned (4 bytes): a misaligned pointer is refused */
  int size_a, size_b;
  ptrdiff_t stride_a, stride_b;
  float spacing_a_mm, spacing_b_mm;
  const uint8_t* mask;                 /* brain mask, size_a x size_b, or NULL (see above) */
  ptrdiff_t mask_stride_a, mask_stride_b;  /* in bytes; both 0 = the same as stride_a, stride_b */
  float centre_a_mm, centre_b_mm;      /* brain-centre models only */
} dpmt_slice;

/* Results point into session memory and stay valid until the next call on the session. */
typedef struct dpmt_result {
  int64_t slice_index;        /* acquisitions pushed since create/reset, minus one */
  int window_count;           /* slices in the window now (<= W) */
  const float* estimates;     /* window_count poses, oldest first; the last is the newest slice */
  const float* newest;        /* = estimates + 4 * (window_count - 1) */
  int horizon;                /* m */
  const float* predictions;   /* m poses for the next m acquisitions */
} dpmt_result;

DPMT_API dpmt_status dpmt_session_push(dpmt_session* session, const dpmt_slice* slice,
                                       dpmt_result* result);
DPMT_API dpmt_status dpmt_session_push_lost(dpmt_session* session, dpmt_result* result);
/* Advances the window's prefix (everything but the next slice), including the recurrent
 * half of the next encoder step, so the next push only costs one spatial-encoder pass, the
 * rest of one encoder step and the decoder. Call it while waiting for the next slice; if the
 * host does not, the next push does it first (and takes longer). Calling it twice is harmless. */
DPMT_API dpmt_status dpmt_session_advance(dpmt_session* session);

/* Full-window inference on network inputs (n slices of S x S, already preprocessed, row-major
 * [t][a][b]; all-zero = lost). n <= W, horizon <= m. Resets the session first. Writes n poses
 * to estimates and `horizon` poses to predictions. */
DPMT_API dpmt_status dpmt_session_run_window(dpmt_session* session, const float* slices, int n,
                                             int horizon, float* estimates, float* predictions);

/* Where the newest pushed slice's canvas was centred: the offsets (mm) of the canvas centre
 * from the slice's centre along the slice's axes a and b (the mask centroid for
 * DPMT_CENTRING_SLICE_MASK models, the given centre otherwise; 0, 0 for a lost slice) and
 * whether the slice was lost. DPMT_ERR_STATE before the first push after create or reset. */
DPMT_API dpmt_status dpmt_session_newest_canvas(dpmt_session* session, float centre_mm[2],
                                                int* is_lost);

/* ------------------------------------------------------------------ geometry
 * World coordinates are those of the stack's affine (NIfTI: RAS+ mm; ISMRMRD/DICOM: LPS mm):
 * the functions below only compose rotations and points, so poses come out in the frame the
 * affine is in. See docs/DESIGN.md, "Poses, frames and world coordinates". */

/* A slice's place in world coordinates: its centre (the point at in-plane offsets 0, 0) and
 * the unit directions of the canvas axes a (e_u) and b (e_v) and of the normal e_n = e_v x e_u
 * (a right-handed frame F = [e_u, e_n, e_v]). */
typedef struct dpmt_slice_frame {
  double centre_mm[3];
  double e_u[3], e_n[3], e_v[3];
} dpmt_slice_frame;

/* How to push the slices of a stored stack so that the model sees them in its training
 * orientation. A stack is voxels data[i + size_i * (j + size_j * k)] (NIfTI order) with a
 * voxel-to-world affine; slice k's canvas pixel (a, b) is
 * data[k * size_i * size_j + offset + a * stride_a + b * stride_b]. The in-plane axes are
 * swapped and flipped (never resampled) so that (e_u, e_v) is, of the eight choices among
 * +-i, +-j, the one closest to the model's training axes: storing a stack with its in-plane
 * axes flipped or swapped (and the affine saying so) gives the same canvases, bit for bit. */
typedef struct dpmt_stack_layout {
  int swap_ij;                 /* 1: canvas axis a runs along the stack's axis j */
  int flip_a, flip_b;          /* 1: canvas axis a (b) runs against its storage axis */
  int size_a, size_b;          /* slice size in canvas axes */
  ptrdiff_t offset;            /* element of canvas pixel (0, 0) within a stored slice */
  ptrdiff_t stride_a, stride_b;
  float spacing_a_mm, spacing_b_mm;
  float slice_spacing_mm;      /* length of the affine's third column */
  double slice_step_mm[3];     /* world step from slice k to k + 1 (the third column) */
  double normal_angle_deg;     /* angle between e_n and the training slice normal, 0..180 */
  dpmt_slice_frame slice0;     /* frame of slice k = 0; slice k's centre adds k * slice_step_mm */
} dpmt_stack_layout;

/* The world frame an affine maps into: it decides which world directions the model's training
 * axes are (coronal e_u = right, e_v = superior). */
typedef enum dpmt_world_frame {
  DPMT_WORLD_RAS = 0, /* NIfTI: x to the right, y anterior, z superior */
  DPMT_WORLD_LPS = 1  /* ISMRMRD and DICOM patient coordinates: x to the left, y posterior, z superior */
} dpmt_world_frame;

/* Tolerance on the affine: the cosine between any two of its columns at most this. */
#define DPMT_AFFINE_ORTHOGONALITY_TOLERANCE 1e-3

/* affine: 4 x 4, row-major, voxel (i, j, k, 1) -> world mm (the last row 0 0 0 1), in the
 * dpmt_world_frame `world_frame`; the layout's frames are in that world frame too. Errors
 * (DPMT_ERR_BAD_INPUT, with the reason): a non-finite entry, a last row other than 0 0 0 1, a
 * singular matrix, columns not orthogonal within the tolerance, pixel sizes outside
 * [DPMT_MIN_SPACING_MM, DPMT_MAX_SPACING_MM), sizes outside 1..DPMT_MAX_SLICE_SIZE. */
DPMT_API dpmt_status dpmt_stack_layout_from_affine(const dpmt_model* model, const double affine[16],
                                                   int world_frame, int size_i, int size_j,
                                                   dpmt_stack_layout* layout);

/* The frame of stack slice k (voxel index k on the third axis; any real k) of a layout from
 * dpmt_stack_layout_from_affine: slice0 with its centre moved by k slice steps. This is the
 * frame to pass as `acquired` to dpmt_tracker_push and dpmt_pose_to_world for that slice.
 * DPMT_ERR_INVALID_ARGUMENT for a null argument or a non-finite k. */
DPMT_API dpmt_status dpmt_stack_layout_slice_frame(const dpmt_stack_layout* layout, double k,
                                                   dpmt_slice_frame* frame);

/* The world pose of a model pose estimated (or predicted) on a slice of `frame`, whose canvas
 * was centred at offsets canvas_centre_mm (dpmt_session_newest_canvas) from the slice centre:
 * rotation_world = F * R(pose) (the anatomy's rotation from its canonical frame to world) as
 * angle-axis radians in [0, pi], and the brain centre in world mm,
 * centre + ca e_u + cb e_v - z e_n. Either output may be NULL.
 * For a prediction made after slice t, pass slice t's frame and canvas centre (the model's pose
 * is relative to the frame it last saw); its brain centre then lies on slice t's plane: for the
 * centre on the target slice's plane, pass the target's planned frame instead (as dpmt track's
 * cx..cz do). The reference of a prescription is the world pose of one estimated slice
 * (dpmt_tracker takes the first slice not lost). dpmt_tracker does all of this for a host. */
DPMT_API dpmt_status dpmt_pose_to_world(const dpmt_slice_frame* frame, const float canvas_centre_mm[2],
                                        const float pose[4], double rotation_world[3],
                                        double brain_centre_mm[3]);

/* Next-slice prescription: the plane to excite so that the slice acquired is the anatomical
 * slice `planned` was at the reference pose. With the world rotations W = F R of the reference
 * and of the prediction (dpmt_pose_to_world) and D = W_pred W_ref^T, the anatomy has turned by D
 * about the brain centre c (the reference's; the tracker's motion model is rotation about
 * the brain centre): the excited plane has centre c + D (planned.centre - c) and axes D e_u,
 * D e_n, D e_v. Rotations are angle-axis radians; centre in world mm. */
DPMT_API dpmt_status dpmt_prescribe(const dpmt_slice_frame* planned, const double reference_rotation_world[3],
                                    const double predicted_rotation_world[3], const double brain_centre_mm[3],
                                    dpmt_slice_frame* excite);

/* Reconstruction hand-off: the rigid transform from a slice as acquired to where its anatomy
 * lay at the reference pose, T(x) = R x + t with R = D^T, D = W_slice W_ref^T, and
 * t = c - R c about the reference's brain centre c (world rotations from dpmt_pose_to_world;
 * R row-major). */
DPMT_API dpmt_status dpmt_slice_to_reference(const double reference_rotation_world[3],
                                             const double slice_rotation_world[3], const double brain_centre_mm[3],
                                             double rotation[9], double translation_mm[3]);

/* Preprocess one slice onto the model's canvas (S x S floats, row-major [a][b]) exactly as
 * push does; for checking and for hosts that cache inputs. On an error the canvas contents
 * are unspecified (a non-finite pixel is found while the slice is being copied). */
DPMT_API dpmt_status dpmt_model_preprocess(const dpmt_model* model, const dpmt_slice* slice,
                                           float* canvas, int* is_lost);

/* ---------------------------------------------------------------------------------- steering
 * The steering entry point (docs/DESIGN.md, "Steering"): a tracker owns a streaming session
 * (horizon 1), the reference pose, the world poses and the policy. A scanner host runs, for
 * every slice t = 0, 1, ...:
 *
 *     dpmt_tracker_next_plane(tracker, &planned[t], &excite, &steered);  (not needed for t = 0)
 *     ... acquire slice t on `excite` ...
 *     dpmt_tracker_push(tracker, &slice, &excite, &result);             (slice NULL: lost)
 *
 * The reference is the first slice that is not lost: its estimated world rotation and brain
 * centre (the anatomy as the operator planned on it). next_plane returns the planned plane moved
 * by the predicted motion since the reference (dpmt_prescribe), or the planned plane itself
 * (`steered` 0) before a reference exists and while the estimated motion is below the gate: the
 * tracker's estimates carry errors of several degrees, so steering small motion only adds them.
 * The gate measures the motion as the mean rotation from the first slices (`gate_anchors`), so
 * that one bad estimate of the reference does not steer, and steers a motion just beyond it part
 * of the way (`ramp_deg`). Every call is allocation-free after create; one tracker is used by one
 * thread at a time (as a session). */
typedef struct dpmt_tracker dpmt_tracker;

typedef struct dpmt_tracker_config {
  int window;       /* 0: the model's training window */
  int threads;      /* worker threads of the session (0 or 1: the calling thread only) */
  int precision;    /* dpmt_precision */
  float gate_deg;   /* steer only when the prediction and the latest `persistence` estimates have all
                       moved at least this far (the gate's motion: from the reference, or the mean from
                       the anchors, gate_anchors below; degrees; 0: always steer; < 0: never) */
  int persistence;  /* estimates in a row beyond the gate (at least 1): one estimate's error alone does not steer */
  int horizon;      /* predictions per push in the result (0: 1); the next plane uses the first */
  int reference;    /* the reference is the first slice not lost at or after this index (-1 or 0: the first not lost) */
  float ramp_deg;   /* a soft gate: a prediction whose gate motion m is at least gate_deg is steered a fraction
                       min(1, (m - gate_deg) / ramp_deg) of the way (along the shortest rotation), so a motion
                       just beyond the gate, often the estimates' own error, moves the plane a little; 0: the whole
                       way (a hard gate). Degrees, 0..180 */
  int gate_anchors; /* the gate measures motion from each of the first gate_anchors slices not lost from the
                       reference on (those older than the slice measured) and takes the mean: one anchor's own
                       error then moves it by a fraction. 1: from the reference only. 1..8 */
} dpmt_tracker_config;

/* The defaults (window 0, threads 1, fp32, the gate below, horizon 1, reference -1). The gate's
 * four were chosen on the validation weeks by dpmt_ref.gate_sweep (docs/DESIGN.md, section 5a). */
#define DPMT_TRACKER_DEFAULT_GATE_DEG 20.0f
#define DPMT_TRACKER_DEFAULT_PERSISTENCE 1
#define DPMT_TRACKER_DEFAULT_RAMP_DEG 0.0f
#define DPMT_TRACKER_DEFAULT_GATE_ANCHORS 4
DPMT_API dpmt_tracker_config dpmt_tracker_default_config(void);

typedef struct dpmt_tracker_result {
  int64_t slice_index;        /* slices pushed before this one */
  int lost;                   /* 1: the slice was lost (no pixels, or none inside its mask) */
  float estimate[4];          /* the model's pose of the slice, in the frame it was acquired on */
  double rotation_world[3];   /* the anatomy's world rotation (angle-axis, radians); lost: the prediction */
  double brain_centre_mm[3];  /* the tracker's brain centre (world mm): the mean of the last `window`
                                 slices' own centres (below), weighted by their mask areas; planes are
                                 steered about it */
  double slice_centre_mm[3];  /* this slice's own centre: its mask's centroid on the acquired plane plus
                                 the estimated through-plane offset (world mm); lost: brain_centre_mm */
  int reference_slice;        /* the reference's slice index, -1 while every slice was lost */
  double motion_deg;          /* the estimated rotation since the reference (degrees; 0 without one) */
  int beyond_gate;            /* estimates in a row (up to this one) beyond the gate */
  float canvas_centre_mm[2];  /* where the slice's canvas was centred, mm from the slice centre along a, b
                                 (dpmt_session_newest_canvas); lost: 0, 0 */
  int horizon;                /* the config's horizon */
  const float* predictions;   /* horizon x 4 poses predicted for the next slices, each in the frame this
                                 slice was acquired on; valid until the next push or destroy */
  double gate_motion_deg;     /* what the gate measured on this estimate: its mean rotation from the anchors
                                 older than it (gate_anchors; degrees; 0 without a reference or when lost) */
} dpmt_tracker_result;

/* config NULL: dpmt_tracker_default_config(). The model must outlive the tracker. */
DPMT_API dpmt_status dpmt_tracker_create(const dpmt_model* model, const dpmt_tracker_config* config,
                                         dpmt_tracker** out_tracker);
DPMT_API dpmt_status dpmt_tracker_destroy(dpmt_tracker** tracker);
/* Pushes the slice acquired on `acquired` (its frame: centre and axes e_u along the slice's a
 * axis, e_v along b, e_n = e_v x e_u; dpmt_stack_layout_from_affine gives it for a stack);
 * slice NULL pushes a lost slice. result may be NULL. */
DPMT_API dpmt_status dpmt_tracker_push(dpmt_tracker* tracker, const dpmt_slice* slice,
                                       const dpmt_slice_frame* acquired, dpmt_tracker_result* result);
/* The plane to excite for the next acquisition, whose planned plane is `planned`; steered
 * (may be NULL) says whether it differs from the planned plane. */
DPMT_API dpmt_status dpmt_tracker_next_plane(dpmt_tracker* tracker, const dpmt_slice_frame* planned,
                                             dpmt_slice_frame* excite, int* steered);

#ifdef __cplusplus
}
#endif
#endif /* DPMT_DPMT_H */
