// SPDX-License-Identifier: Apache-2.0
// Every kind of bad model file gets a clear status and message, and never a crash.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>

#include "model_file_edit.h"

TEST_F(ModelFiles, GoodFileLoads) {
  LoadResult r = load_bytes(good_);
  EXPECT_EQ(r.status, DPMT_OK) << r.message;
  // And the mutation helper itself round-trips to a loadable file.
  EXPECT_EQ(load_bytes(mutate(good_, [](dpmt::fb::ModelT&) {})).status, DPMT_OK);
}

TEST_F(ModelFiles, MissingFile) {
  dpmt_model* m = nullptr;
  EXPECT_EQ(dpmt_model_load_file("/nonexistent/dir/model.dpmt", &m), DPMT_ERR_IO);
  EXPECT_NE(std::string(dpmt_last_error()).find("cannot open"), std::string::npos);
  EXPECT_EQ(m, nullptr);
  EXPECT_EQ(dpmt_model_load_file("/", &m), DPMT_ERR_IO) << dpmt_last_error();
}

TEST_F(ModelFiles, TooSmall) {
  EXPECT_LOAD_FAILS(std::vector<uint8_t>{}, DPMT_ERR_BAD_MODEL, "empty");
  EXPECT_LOAD_FAILS(std::vector<uint8_t>(5, 0), DPMT_ERR_BAD_MODEL, "too small");
}

TEST_F(ModelFiles, ForeignFile) {
  std::vector<uint8_t> png = {0x89, 'P', 'N', 'G', 0x0d, 0x0a, 0x1a, 0x0a, 0, 0, 0, 13, 'I', 'H', 'D', 'R'};
  EXPECT_LOAD_FAILS(png, DPMT_ERR_BAD_MODEL, "not a dpmt model file");
  auto other = good_;
  std::memcpy(other.data() + 8, "TFL3", 4);
  EXPECT_LOAD_FAILS(other, DPMT_ERR_BAD_MODEL, "'TFL3'");
}

TEST_F(ModelFiles, TruncatedAtManyLengths) {
  for (size_t len : {size_t(8), size_t(64), good_.size() / 3, good_.size() / 2, good_.size() - 1}) {
    std::vector<uint8_t> t(good_.begin(), good_.begin() + long(len));
    LoadResult r = load_bytes(t);
    EXPECT_EQ(r.status, DPMT_ERR_BAD_MODEL) << "length " << len << ": " << r.message;
    EXPECT_FALSE(r.message.empty());
  }
  std::vector<uint8_t> t(good_.begin(), good_.begin() + long(good_.size() / 2));
  EXPECT_LOAD_FAILS(t, DPMT_ERR_BAD_MODEL, "truncated");
  auto longer = good_;
  longer.push_back(0);
  EXPECT_LOAD_FAILS(longer, DPMT_ERR_BAD_MODEL, "trailing bytes");
}

TEST_F(ModelFiles, CorruptBytesNeverCrash) {
  std::mt19937 g(3);
  int rejected = 0;
  for (int trial = 0; trial < 300; ++trial) {
    auto c = good_;
    std::uniform_int_distribution<size_t> pos(8, c.size() - 1);
    for (int k = 0; k < 8; ++k) c[pos(g)] ^= uint8_t(1 + g() % 255);
    LoadResult r = load_bytes(c);
    // A flip inside weight data can leave a valid file; anything else must be rejected cleanly.
    EXPECT_TRUE(r.status == DPMT_OK || r.status == DPMT_ERR_BAD_MODEL || r.status == DPMT_ERR_UNSUPPORTED)
        << dpmt_status_name(r.status) << ": " << r.message;
    rejected += r.status != DPMT_OK;
  }
  EXPECT_GT(rejected, 0);
  // Corrupting the root offset is always caught.
  auto c = good_;
  c[4] = 0xff;
  c[5] = 0xff;
  c[6] = 0xff;
  EXPECT_LOAD_FAILS(c, DPMT_ERR_BAD_MODEL, "corrupt");
}

TEST_F(ModelFiles, WrongSchemaVersion) {
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.schema_version = 3; }), DPMT_ERR_UNSUPPORTED,
                    "schema version 3");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.schema_version = 0; }), DPMT_ERR_BAD_MODEL,
                    "schema version 0");
}

TEST_F(ModelFiles, ShapeInconsistent) {
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { tensor(m, "cnn.2.conv.weight")->shape[1] += 1; }),
                    DPMT_ERR_BAD_MODEL, "tensor 'cnn.2.conv.weight' has shape");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { tensor(m, "encoder.weight_hh")->data.resize(12); }),
                    DPMT_ERR_BAD_MODEL, "'encoder.weight_hh' holds 12 bytes");
  EXPECT_LOAD_FAILS(mutate(good_,
                           [](auto& m) {
                             auto& v = m.tensors;
                             for (size_t i = 0; i < v.size(); ++i)
                               if (v[i]->name == "dec_heads.pos_z.bias") v.erase(v.begin() + long(i));
                           }),
                    DPMT_ERR_BAD_MODEL, "missing tensor 'dec_heads.pos_z.bias'");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks[1]->out_channels += 1; }),
                    DPMT_ERR_BAD_MODEL, "tensor 'cnn.1.conv.weight' has shape");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks[2]->in_channels += 1; }),
                    DPMT_ERR_BAD_MODEL, "block 2: in channels");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->feature_size += 1; }),
                    DPMT_ERR_BAD_MODEL, "feature size");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->decoder->hidden_size = 7; }),
                    DPMT_ERR_BAD_MODEL, "decoder hidden size");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks[0]->bn_epsilon = 0.f; }),
                    DPMT_ERR_BAD_MODEL, "epsilon");
  EXPECT_LOAD_FAILS(mutate(good_,
                           [](auto& m) {
                             auto* t = tensor(m, "enc_heads.pos_z.weight");
                             float nan = NAN;
                             std::memcpy(t->data.data(), &nan, 4);
                           }),
                    DPMT_ERR_BAD_MODEL, "NaN");
  EXPECT_LOAD_FAILS(mutate(good_,
                           [](auto& m) {
                             auto copy = std::make_unique<dpmt::fb::TensorT>(*tensor(m, "encoder.bias_ih"));
                             m.tensors.push_back(std::move(copy));
                           }),
                    DPMT_ERR_BAD_MODEL, "appears twice");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { tensor(m, "encoder.bias_ih")->dtype = dpmt::fb::DType_bfloat16; }),
                    DPMT_ERR_UNSUPPORTED, "dtype");
}

TEST_F(ModelFiles, SizesAreBoundedBeforeAllocation) {
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->input_size = 1 << 30; }),
                    DPMT_ERR_BAD_MODEL, "input size is 1073741824");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks[0]->kernel = 1000; }),
                    DPMT_ERR_BAD_MODEL, "kernel is 1000");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks[0]->out_channels = -3; }),
                    DPMT_ERR_BAD_MODEL, "out channels is -3");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->encoder->hidden_size = 1 << 28; }),
                    DPMT_ERR_BAD_MODEL, "encoder hidden size");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->blocks.clear(); }),
                    DPMT_ERR_BAD_MODEL, "number of conv blocks is 0");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture.reset(); }), DPMT_ERR_BAD_MODEL,
                    "no architecture");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.self_tests[0]->window = 3; }), DPMT_ERR_BAD_MODEL,
                    "self-test 0");
}

TEST(ModelApi, NullArgumentsAndDestroyWithSessions) {
  dpmt_model* m = nullptr;
  EXPECT_EQ(dpmt_model_load_file(nullptr, &m), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_model_load_file("x", nullptr), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_model_destroy(nullptr), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_model_info info{};
  EXPECT_EQ(dpmt_model_get_info(nullptr, &info), DPMT_ERR_INVALID_ARGUMENT);
  m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_session_config cfg{10, 5, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_ERR_STATE);
  EXPECT_NE(std::string(dpmt_last_error()).find("1 session"), std::string::npos);
  ASSERT_NE(m, nullptr);
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  EXPECT_EQ(s, nullptr);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
  EXPECT_EQ(m, nullptr);
}

// The weight bytes count every stored form: at least the fp32 parameters plus the matrices'
// bf16-stored copies and the decoder's int8 ones, and not wildly more.
TEST(ModelApi, WeightBytesCountEveryForm) {
  size_t bytes = 0;
  EXPECT_EQ(dpmt_model_weight_bytes(nullptr, &bytes), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_model* m = load_test_model("paper");
  ASSERT_NE(m, nullptr);
  EXPECT_EQ(dpmt_model_weight_bytes(m, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  ASSERT_EQ(dpmt_model_weight_bytes(m, &bytes), DPMT_OK) << dpmt_last_error();
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  const size_t H = size_t(info.hidden_size), F = size_t(info.feature_size);
  const size_t heads = info.split_heads ? 2 * H * H : 0;                     // each head's hidden layers
  const size_t stored16 = 4 * H * (F + H) + 4 * H * H + 2 * heads;           // encoder w_ih, w_hh; decoder w_hh
  const size_t stored8 = 4 * H * H + heads;                                  // the decoder's
  const size_t lower = size_t(info.parameters) * 4 + 2 * stored16 + stored8;
  EXPECT_GE(bytes, lower);
  EXPECT_LT(bytes, 3 * lower);
  std::printf("paper config: %zu weight bytes (fp32 parameters alone %zu)\n", bytes, size_t(info.parameters) * 4);
  dpmt_model_destroy(&m);
}

TEST(ModelApi, SelfTestsPass) {
  for (const char* name : {"small", "small_hard_single", "paper"}) {
    dpmt_model* m = load_test_model(name);
    ASSERT_NE(m, nullptr);
    dpmt_model_info info{};
    ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
    ASSERT_GT(info.num_self_tests, 0);
    for (int i = 0; i < info.num_self_tests; ++i) {
      dpmt_self_test_result r{};
      EXPECT_EQ(dpmt_model_run_self_test(m, i, &r), DPMT_OK) << name << ": " << dpmt_last_error();
      EXPECT_LE(r.max_abs_error_estimates, 1e-4f);
      EXPECT_LE(r.max_abs_error_predictions, 1e-4f);
    }
    dpmt_model_destroy(&m);
  }
}

// The kernel each block runs: with AVX-512 the paper configuration's strided block 1 goes through
// its phase split, blocks 2-4 run Winograd F(2x2, 3x3) (fp32 and bf16), block 5 (3 x 3 tiles) its
// channel-vector variant and the 3 x 3 block 6 channel-major; with AVX2 or NEON the direct
// kernel runs blocks 1-5 (block 1 over its phase split) and block 6 channel-major.
TEST(ModelApi, BlockKernelChoice) {
  dpmt_model* m = load_test_model("paper");
  ASSERT_NE(m, nullptr);
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  EXPECT_EQ(dpmt_model_block_kernel(m, -1), nullptr);
  EXPECT_EQ(dpmt_model_block_kernel(m, info.num_blocks), nullptr);
  EXPECT_NE(std::string(dpmt_last_error()).find("out of range"), std::string::npos);
  EXPECT_EQ(dpmt_model_block_kernel(nullptr, 0), nullptr);
  const std::string isa = info.kernels;
  ASSERT_EQ(info.num_blocks, 6);
  if (isa == "reference") {
    for (int i = 0; i < info.num_blocks; ++i) EXPECT_STREQ(dpmt_model_block_kernel(m, i), "reference");
  } else {
    // avx2 / neon have the Winograd tile-block entry (from 8 tiles on) but not the
    // channel-vector one, which avx512 runs block 5 with
    const bool cv = isa == "avx512";
    const char* expect[6] = {"direct-phase", "winograd", "winograd", "winograd", cv ? "winograd-cv" : "winograd",
                             "channel-major"};
    for (int i = 0; i < 6; ++i) EXPECT_STREQ(dpmt_model_block_kernel(m, i), expect[i]) << isa << ", block " << i + 1;
  }
  dpmt_model_destroy(&m);
}

// The C++ wrapper: loads, reports, and turns every error status into dpmt::Error.
TEST(ModelApi, CppWrapper) {
  dpmt::Model m(test_model_path("small"));
  EXPECT_GT(m.info().num_blocks, 0);
  EXPECT_FALSE(m.block_kernel(0).empty());
  EXPECT_GT(m.block(0).macs, 0);
  try {
    m.block_kernel(999);
    ADD_FAILURE() << "no exception for a bad block index";
  } catch (const dpmt::Error& e) {
    EXPECT_EQ(e.status(), DPMT_ERR_INVALID_ARGUMENT);
    EXPECT_NE(std::string(e.what()).find("out of range"), std::string::npos);
  }
  EXPECT_THROW(dpmt::Model("/nonexistent.dpmt"), dpmt::Error);
}

// A mistyped kernel override is an error at load, not a silent fallback; every documented
// value loads and passes the embedded self-tests.
TEST(ModelApi, KernelOverrideEnvironment) {
  const std::string path = test_model_path("small");
  dpmt_model* m = nullptr;
  setenv("DPMT_KERNELS", "direct_first", 1);
  EXPECT_EQ(dpmt_model_load_file(path.c_str(), &m), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("DPMT_KERNELS=direct_first"), std::string::npos);
  for (const char* v : {"reference", "pixel-tiles", "no-direct", "direct-first", ""}) {
    setenv("DPMT_KERNELS", v, 1);
    ASSERT_EQ(dpmt_model_load_file(path.c_str(), &m), DPMT_OK) << v << ": " << dpmt_last_error();
    dpmt_self_test_result r{};
    EXPECT_EQ(dpmt_model_run_self_test(m, 0, &r), DPMT_OK) << v << ": " << dpmt_last_error();
    dpmt_model_destroy(&m);
  }
  unsetenv("DPMT_KERNELS");
}

TEST_F(ModelFiles, AModelInAMisalignedCallerBufferLoads) {
  // The FlatBuffers verifier checks alignment relative to the buffer's start; the loader
  // reads a buffer at an odd address from an aligned copy (the UBSan build checks the reads).
  for (size_t shift : {1, 2, 4}) {
    std::vector<uint8_t> buf(good_.size() + 8);
    uint8_t* p = buf.data() + (8 - reinterpret_cast<uintptr_t>(buf.data()) % 8) % 8 + shift;
    if (p + good_.size() > buf.data() + buf.size()) p -= 8;
    std::memcpy(p, good_.data(), good_.size());
    dpmt_model* m = nullptr;
    ASSERT_EQ(dpmt_model_load_buffer(p, good_.size(), &m), DPMT_OK) << shift << ": " << dpmt_last_error();
    dpmt_model_destroy(&m);
  }
}

TEST_F(ModelFiles, FuzzFindingMisalignedInt64VectorIsNoLongerUndefined) {
  // fuzz/fuzz_model found a file whose tensor shape vector ([long]) sits at an address that is
  // 4- but not 8-aligned (the verifier checks only the length field); the loader read it
  // with a typed 8-byte load. Now it copies the bytes; under UBSan this test would report.
  const auto bytes = read_bytes(std::string(DPMT_TEST_DATA) + "/fuzz_misaligned_shape.dpmt");
  ASSERT_GT(bytes.size(), 1000u);
  LoadResult r = load_bytes(bytes);
  EXPECT_TRUE(r.status == DPMT_OK || r.status == DPMT_ERR_BAD_MODEL || r.status == DPMT_ERR_UNSUPPORTED)
      << r.status << " " << r.message;
}

TEST_F(ModelFiles, AnEmptyShapeVectorIsABadModel) {
  // fuzz/fuzz_model: an empty [long] shape vector (the bytewise copy must not be handed a null
  // pointer; UBSan build).
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { tensor(m, "encoder.bias_ih")->shape.clear(); }),
                    DPMT_ERR_BAD_MODEL, "has shape []");
}

// The trained heads' z convention stays inside the engine: public poses carry z less the model
// file's z_offset_mm (64 for every shipped model). A file with another offset publishes z
// shifted by the difference, its self-tests (recorded in the network's convention) still pass,
// and a non-finite or absurd offset is a bad model.
TEST_F(ModelFiles, PublicZIsThePlainOffset) {
  std::vector<float> e64, p64, e70, p70;
  run_four(good_, 0, e64, p64);
  run_four(mutate(good_, [](auto& m) { m.architecture->z_offset_mm = 70.f; }), 0, e70, p70);
  for (size_t i = 0; i < e64.size(); ++i)
    EXPECT_NEAR(e70[i], e64[i] - (i % 4 == 3 ? 6.f : 0.f), 1e-4f) << i;
  for (size_t i = 0; i < p64.size(); ++i)
    EXPECT_NEAR(p70[i], p64[i] - (i % 4 == 3 ? 6.f : 0.f), 1e-4f) << i;
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->z_offset_mm = NAN; }), DPMT_ERR_BAD_MODEL,
                    "z offset");
  EXPECT_LOAD_FAILS(mutate(good_, [](auto& m) { m.architecture->z_offset_mm = 5000.f; }), DPMT_ERR_BAD_MODEL,
                    "z offset");
}
