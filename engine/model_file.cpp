// SPDX-License-Identifier: Apache-2.0
// Reading a model file: FlatBuffers verifier first, then semantic checks that bound every size,
// then the tensors (batch norm folded into the convolutions). prepare_model (engine/prepare.cpp)
// then chooses the kernels and packs the weights. Nothing here runs on the push path.
#include "engine/model.h"
#include "engine/correction.h"

#include <algorithm>
#include <cmath>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <sstream>

#include <sys/stat.h>

#include "dpmt_generated.h"

namespace dpmt {
namespace fb = ::dpmtfb;  // the schema's generated code
}

namespace dpmt::engine {

namespace {

constexpr uint32_t kSchemaVersion = fb::SchemaVersion_current;  // the newest version this engine reads (the schema's)
constexpr uint32_t kOldestSchemaVersion = 1;

[[noreturn]] void bad(const std::string& msg) { throw Error(DPMT_ERR_BAD_MODEL, msg); }

void check_range(const char* what, int64_t v, int64_t lo, int64_t hi) {
  if (v < lo || v > hi) {
    std::ostringstream os;
    os << what << " is " << v << ", must be in [" << lo << ", " << hi << "]";
    bad(os.str());
  }
}

std::string shape_str(const std::vector<int64_t>& s) {
  std::ostringstream os;
  os << "[";
  for (size_t i = 0; i < s.size(); ++i) os << (i ? ", " : "") << s[i];
  os << "]";
  return os.str();
}

class TensorTable {
 public:
  explicit TensorTable(const flatbuffers::Vector<flatbuffers::Offset<fb::Tensor>>* tensors) {
    if (!tensors) bad("the file has no tensors");
    for (const fb::Tensor* t : *tensors) {
      if (!t->name()) bad("a tensor has no name");
      std::string name = t->name()->str();
      if (!map_.emplace(name, t).second) bad("tensor '" + name + "' appears twice");
    }
  }

  // Returns the tensor as float32 after checking its shape, dtype, size and values.
  Weights<float> get(const std::string& name, const std::vector<int64_t>& shape) {
    auto it = map_.find(name);
    if (it == map_.end()) bad("missing tensor '" + name + "' (expected shape " + shape_str(shape) + ")");
    const fb::Tensor* t = it->second;
    used_++;
    // The elements are copied bytewise: the FlatBuffers verifier checks a vector's 4-byte
    // length for alignment, not its 8-byte elements, so a corrupt file can place them
    // misaligned (a typed read would be undefined behaviour; found by fuzz/fuzz_model).
    std::vector<int64_t> got;
    if (t->shape()) {
      got.resize(t->shape()->size());
      if (!got.empty()) std::memcpy(got.data(), t->shape()->Data(), got.size() * sizeof(int64_t));
      for (int64_t& v : got) v = flatbuffers::EndianScalar(v);
    }
    if (got != shape)
      bad("tensor '" + name + "' has shape " + shape_str(got) + ", the architecture needs " +
          shape_str(shape));
    if (t->dtype() != fb::DType_float32)
      throw Error(DPMT_ERR_UNSUPPORTED, "tensor '" + name + "' has dtype " +
                                            std::string(fb::EnumNameDType(t->dtype())) +
                                            "; this engine reads float32 weights");
    size_t n = 1;
    for (int64_t d : shape) n *= static_cast<size_t>(d);
    const size_t bytes = t->data() ? t->data()->size() : 0;
    if (bytes != n * sizeof(float)) {
      std::ostringstream os;
      os << "tensor '" << name << "' holds " << bytes << " bytes, its shape needs " << n * 4;
      bad(os.str());
    }
    Weights<float> v(n);
    if (n) std::memcpy(v.data(), t->data()->data(), bytes);
    for (size_t i = 0; i < n; ++i)
      if (!std::isfinite(v[i])) bad("tensor '" + name + "' contains NaN or infinite values");
    return v;
  }

  void check_all_used() const {
    if (used_ == map_.size()) return;
    std::ostringstream os;
    os << "the file has " << map_.size() - used_ << " tensor(s) this architecture does not use";
    bad(os.str());
  }

 private:
  std::map<std::string, const fb::Tensor*> map_;
  size_t used_ = 0;
};

kernels::Gate read_gate(const fb::Lstm* l, const char* which) {
  if (l->gate_activation() == fb::GateActivation_sigmoid) return kernels::Gate::sigmoid;
  if (l->gate_activation() == fb::GateActivation_hard_sigmoid) return kernels::Gate::hard_sigmoid;
  throw Error(DPMT_ERR_UNSUPPORTED, std::string(which) + " LSTM has an unknown gate activation");
}

LstmW read_lstm(TensorTable& tt, const std::string& prefix, int input, int hidden, kernels::Gate g) {
  LstmW l;
  l.input = input;
  l.hidden = hidden;
  l.gate = g;
  const int64_t H4 = 4 * int64_t(hidden);
  l.w_ih = tt.get(prefix + ".weight_ih", {H4, input});
  l.w_hh = tt.get(prefix + ".weight_hh", {H4, hidden});
  Weights<float> bih = tt.get(prefix + ".bias_ih", {H4});
  Weights<float> bhh = tt.get(prefix + ".bias_hh", {H4});
  l.bias.resize(H4);
  for (int64_t i = 0; i < H4; ++i) l.bias[i] = bih[i] + bhh[i];
  if (input <= LstmW::kSmallInput) {  // vectorised over gate rows by lstm_input_add
    l.w_ih_t.resize(size_t(H4) * input);
    for (int64_t r = 0; r < H4; ++r)
      for (int i = 0; i < input; ++i) l.w_ih_t[size_t(i) * H4 + r] = l.w_ih[size_t(r) * input + i];
  }
  return l;
}

HeadsW read_heads(TensorTable& tt, const std::string& p, bool split, int H) {
  HeadsW h;
  h.split = split;
  if (split) {
    Weights<float> w1 = tt.get(p + ".rot_xy_hidden.weight", {H, H});
    Weights<float> b1 = tt.get(p + ".rot_xy_hidden.bias", {H});
    Weights<float> w2 = tt.get(p + ".rot_z_hidden.weight", {H, H});
    Weights<float> b2 = tt.get(p + ".rot_z_hidden.bias", {H});
    h.hidden_w = w1;
    h.hidden_w.insert(h.hidden_w.end(), w2.begin(), w2.end());
    h.hidden_b = b1;
    h.hidden_b.insert(h.hidden_b.end(), b2.begin(), b2.end());
    h.xy_w = tt.get(p + ".rot_xy_out.weight", {2, H});
    h.xy_b = tt.get(p + ".rot_xy_out.bias", {2});
    h.z_w = tt.get(p + ".rot_z_out.weight", {1, H});
    h.z_b = tt.get(p + ".rot_z_out.bias", {1});
  } else {
    h.rot_w = tt.get(p + ".rot.weight", {3, H});
    h.rot_b = tt.get(p + ".rot.bias", {3});
  }
  h.pos_w = tt.get(p + ".pos_z.weight", {1, H});
  h.pos_b = tt.get(p + ".pos_z.bias", {1});
  return h;
}

template <typename T>
size_t vec_size(const flatbuffers::Vector<T>* v) { return v ? v->size() : 0; }

// The size prefix, identifier, FlatBuffers verification and schema version; the root table.
const fb::Model* verified_root(const uint8_t* data, size_t nbytes) {
  if (nbytes < 12) bad("file is too small to be a dpmt model (" + std::to_string(nbytes) + " bytes)");
  if (nbytes > Limits::kMaxFileBytes) bad("file is larger than 2 GiB");
  if (!fb::SizePrefixedModelBufferHasIdentifier(data)) {
    char id[5] = {0};
    std::memcpy(id, data + 8, 4);
    for (char& c : id)
      if (c && (c < 32 || c > 126)) c = '?';
    bad(std::string("not a dpmt model file (file identifier '") + id + "', expected 'DPMT')");
  }
  uint32_t prefix = 0;
  std::memcpy(&prefix, data, 4);
  if (size_t(prefix) + 4 != nbytes)
    bad("the model file is truncated or has trailing bytes (header says " + std::to_string(size_t(prefix) + 4) +
        " bytes, got " + std::to_string(nbytes) + ")");
  flatbuffers::Verifier verifier(data, nbytes, 64, 1000000);
  if (!fb::VerifySizePrefixedModelBuffer(verifier))
    bad("the model file is corrupt (FlatBuffers verification failed)");
  const fb::Model* m = fb::GetSizePrefixedModel(data);
  if (m->schema_version() > kSchemaVersion || m->schema_version() < kOldestSchemaVersion) {
    throw Error(m->schema_version() > kSchemaVersion ? DPMT_ERR_UNSUPPORTED : DPMT_ERR_BAD_MODEL,
                "model file has schema version " + std::to_string(m->schema_version()) +
                    ", this engine reads versions " + std::to_string(kOldestSchemaVersion) + " to " +
                    std::to_string(kSchemaVersion));
  }
  return m;
}

// The architecture's scalar fields, each checked.
void read_architecture(const fb::Architecture* a, Model& model) {
  check_range("input size", a->input_size(), 4, Limits::kMaxInputSize);
  model.input_size = a->input_size();
  if (!std::isfinite(a->field_of_view_mm()) || a->field_of_view_mm() <= 0.f ||
      a->field_of_view_mm() > 1000.f)
    bad("field of view must be a positive number of mm");
  model.fov_mm = a->field_of_view_mm();
  check_range("training window", a->training_window(), 1, Limits::kMaxWindow);
  model.training_window = a->training_window();
  check_range("pose size", a->pose_size(), DPMT_POSE_SIZE, DPMT_POSE_SIZE);
  check_range("number of conv blocks", int64_t(vec_size(a->blocks())), 1, Limits::kMaxBlocks);
  if (a->head_variant() != fb::HeadVariant_split && a->head_variant() != fb::HeadVariant_single)
    throw Error(DPMT_ERR_UNSUPPORTED, "unknown head variant");
  if (a->centring() != fb::Centring_brain_centre && a->centring() != fb::Centring_slice_mask)
    throw Error(DPMT_ERR_UNSUPPORTED, "unknown canvas centring " + std::to_string(int(a->centring())));
  model.slice_mask_centring = a->centring() == fb::Centring_slice_mask;
  model.decoder_residual = a->decoder_residual();
  const int normal = int(a->training_slice_normal());
  if (normal < int(fb::SliceNormal_MIN) || normal > int(fb::SliceNormal_MAX))
    throw Error(DPMT_ERR_UNSUPPORTED, "unknown training slice normal " + std::to_string(normal));
  model.training_slice_normal = normal;
  const float gap = a->training_gap_mm();
  if (!(std::isfinite(gap) && gap > 0.f && gap < 1000.f))
    bad("training gap must be a positive number of mm below 1000");
  model.training_gap_mm = gap;
  const float z_offset = a->z_offset_mm();
  if (!(std::isfinite(z_offset) && std::fabs(z_offset) < 1000.f)) bad("z offset must be a number of mm within +-1000");
  model.z_offset_mm = z_offset;
}

// The conv blocks: shapes checked against each other, tensors read, batch norm folded.
void read_blocks(const fb::Architecture* a, TensorTable& tt, Model& model) {
  int size = model.input_size, cin = 1;
  for (size_t i = 0; i < a->blocks()->size(); ++i) {
    const fb::ConvBlock* b = a->blocks()->Get(i);
    const std::string p = "cnn." + std::to_string(i) + ".";
    const std::string where = "block " + std::to_string(i) + ": ";
    check_range((where + "kernel").c_str(), b->kernel(), 1, Limits::kMaxKernel);
    check_range((where + "stride").c_str(), b->stride(), 1, Limits::kMaxStride);
    for (int pad : {b->pad_top(), b->pad_bottom(), b->pad_left(), b->pad_right()})
      check_range((where + "padding").c_str(), pad, 0, b->kernel() - 1);
    check_range((where + "out channels").c_str(), b->out_channels(), 1, Limits::kMaxChannels);
    if (b->in_channels() != cin)
      bad(where + "in channels is " + std::to_string(b->in_channels()) + ", the previous block gives " +
          std::to_string(cin));
    if (!(b->bn_epsilon() > 0.f) || !std::isfinite(b->bn_epsilon()))
      bad(where + "batch-norm epsilon must be positive");
    ConvBlockW w;
    w.shape.in_channels = cin;
    w.shape.in_h = w.shape.in_w = size;
    w.shape.out_channels = b->out_channels();
    w.shape.kernel = b->kernel();
    w.shape.stride = b->stride();
    w.shape.pad_top = b->pad_top();
    w.shape.pad_left = b->pad_left();
    w.pad_bottom = b->pad_bottom();
    w.pad_right = b->pad_right();
    const int oh = (size + b->pad_top() + b->pad_bottom() - b->kernel()) / b->stride() + 1;
    const int ow = (size + b->pad_left() + b->pad_right() - b->kernel()) / b->stride() + 1;
    if (size + b->pad_top() + b->pad_bottom() < b->kernel() || oh < 1 || ow < 1)
      bad(where + "the convolution output is empty for input size " + std::to_string(size));
    if (oh != ow) bad(where + "padding makes the output non-square");
    w.shape.out_h = oh;
    w.shape.out_w = ow;
    w.pool = b->pool();
    w.out_h = w.pool ? oh / 2 : oh;
    w.out_w = w.pool ? ow / 2 : ow;
    if (w.out_h < 1) bad(where + "pooling leaves an empty output");
    w.bn_epsilon = b->bn_epsilon();
    const int O = w.shape.out_channels, k = w.shape.kernel;
    Weights<float> cw = tt.get(p + "conv.weight", {O, cin, k, k});
    Weights<float> cb = tt.get(p + "conv.bias", {O});
    Weights<float> g = tt.get(p + "bn.weight", {O});
    Weights<float> be = tt.get(p + "bn.bias", {O});
    Weights<float> mu = tt.get(p + "bn.running_mean", {O});
    Weights<float> var = tt.get(p + "bn.running_var", {O});
    w.slope = tt.get(p + "prelu.weight", {O});
    // Fold batch norm (inference statistics) into the convolution, in double precision.
    const size_t K = size_t(w.shape.K());
    w.weight.resize(cw.size());
    w.bias.resize(O);
    for (int n = 0; n < O; ++n) {
      if (var[n] < 0.f) bad(p + "bn.running_var has a negative variance");
      const double scale = double(g[n]) / std::sqrt(double(var[n]) + double(w.bn_epsilon));
      for (size_t j = 0; j < K; ++j) w.weight[n * K + j] = float(double(cw[n * K + j]) * scale);
      w.bias[n] = float((double(cb[n]) - double(mu[n])) * scale + double(be[n]));
    }
    model.blocks.push_back(std::move(w));
    size = model.blocks.back().out_h;
    cin = O;
  }
  const int64_t feat = int64_t(cin) * size * size;
  if (feat > Limits::kMaxFeature) bad("feature size " + std::to_string(feat) + " is too large");
  if (a->feature_size() != feat)
    bad("feature size is " + std::to_string(a->feature_size()) + ", the conv blocks give " +
        std::to_string(feat));
  model.feature_size = int(feat);
}

// The two LSTMs and their heads.
void read_recurrent(const fb::Architecture* a, TensorTable& tt, Model& model) {
  const int64_t feat = model.feature_size;
  const fb::Lstm* enc = a->encoder();
  const fb::Lstm* dec = a->decoder();
  if (!enc || !dec) bad("the architecture lacks an encoder or decoder LSTM");
  check_range("encoder hidden size", enc->hidden_size(), 1, Limits::kMaxHidden);
  if (enc->input_size() != feat)
    bad("encoder LSTM input size is " + std::to_string(enc->input_size()) +
        ", the feature size is " + std::to_string(feat));
  if (dec->hidden_size() != enc->hidden_size())
    bad("decoder hidden size " + std::to_string(dec->hidden_size()) +
        " differs from the encoder's " + std::to_string(enc->hidden_size()));
  if (dec->input_size() != DPMT_POSE_SIZE)
    bad("decoder LSTM input size is " + std::to_string(dec->input_size()) + ", must be 4 (a pose)");
  const int H = enc->hidden_size();
  model.encoder = read_lstm(tt, "encoder", int(feat), H, read_gate(enc, "encoder"));
  model.decoder = read_lstm(tt, "decoder", DPMT_POSE_SIZE, H, read_gate(dec, "decoder"));
  const bool split = a->head_variant() == fb::HeadVariant_split;
  model.enc_heads = read_heads(tt, "enc_heads", split, H);
  model.dec_heads = read_heads(tt, "dec_heads", split, H);
  model.dec_heads.z_relu = !model.decoder_residual;
}

void read_provenance(const fb::Model* m, Model& model) {
  if (const fb::Provenance* pv = m->provenance()) {
    auto put = [&](const char* key, const flatbuffers::String* s) {
      model.provenance[key] = s ? s->str() : "";
    };
    put("converter_version", pv->converter_version());
    put("source_file", pv->source_file());
    put("source_sha256", pv->source_sha256());
    put("training_config", pv->training_config());
    put("created_utc", pv->created_utc());
    put("notes", pv->notes());
  }
}

// The embedded self-tests (inputs and the PyTorch reference's outputs), checked.
void read_self_tests(const fb::Model* m, Model& model) {
  if (const auto* tests = m->self_tests()) {
    const size_t S2 = size_t(model.input_size) * model.input_size;
    for (size_t i = 0; i < tests->size(); ++i) {
      const fb::SelfTest* t = tests->Get(i);
      const std::string where = "self-test " + std::to_string(i) + ": ";
      check_range((where + "window").c_str(), t->window(), 1, Limits::kMaxWindow);
      check_range((where + "horizon").c_str(), t->horizon(), 0, Limits::kMaxHorizon);
      if (vec_size(t->slices()) != size_t(t->window()) * S2 ||
          vec_size(t->estimates()) != size_t(t->window()) * DPMT_POSE_SIZE ||
          vec_size(t->predictions()) != size_t(t->horizon()) * DPMT_POSE_SIZE)
        bad(where + "vector sizes do not match its window and horizon");
      if (!(t->tolerance() > 0.f) || !std::isfinite(t->tolerance()))
        bad(where + "tolerance must be positive");
      SelfTestData d;
      d.window = t->window();
      d.horizon = t->horizon();
      d.tolerance = t->tolerance();
      d.slices.assign(t->slices()->begin(), t->slices()->end());
      d.estimates.assign(t->estimates()->begin(), t->estimates()->end());
      d.predictions.assign(t->predictions()->begin(), t->predictions()->end());
      if (t->lost_slices()) d.lost.assign(t->lost_slices()->begin(), t->lost_slices()->end());
      for (int l : d.lost) check_range((where + "lost slice index").c_str(), l, 0, d.window - 1);
      for (float v : d.slices)
        if (!std::isfinite(v)) bad(where + "input contains non-finite values");
      model.self_tests.push_back(std::move(d));
    }
  }
}

int64_t count_parameters(const Model& model) {
  int64_t params = 0;
  for (const ConvBlockW& b : model.blocks) params += int64_t(b.weight.size()) + 6 * int64_t(b.bias.size());
  for (const LstmW* l : {&model.encoder, &model.decoder})
    params += int64_t(l->w_ih.size() + l->w_hh.size() + 2 * l->bias.size());
  for (const HeadsW* h : {&model.enc_heads, &model.dec_heads})
    params += int64_t(h->hidden_w.size() + h->hidden_b.size() + h->xy_w.size() + h->xy_b.size() +
                      h->z_w.size() + h->z_b.size() + h->rot_w.size() + h->rot_b.size() +
                      h->pos_w.size() + h->pos_b.size());
  return params;
}

}  // namespace

std::unique_ptr<Model> Model::load(const uint8_t* data, size_t nbytes) {
  if (!data) throw Error(DPMT_ERR_INVALID_ARGUMENT, "model buffer is null");
  // The verifier checks alignment relative to the buffer's start, so the start itself must be
  // aligned: a caller's buffer at any other address is read from an aligned copy.
  if (reinterpret_cast<uintptr_t>(data) % alignof(uint64_t) != 0 && nbytes <= Limits::kMaxFileBytes) {
    std::vector<uint64_t> aligned((nbytes + 7) / 8);
    std::memcpy(aligned.data(), data, nbytes);
    return load(reinterpret_cast<const uint8_t*>(aligned.data()), nbytes);
  }
  const fb::Model* m = verified_root(data, nbytes);
  const fb::Architecture* a = m->architecture();
  if (!a) bad("the file has no architecture");
  auto model = std::make_unique<Model>();
  read_architecture(a, *model);
  TensorTable tt(m->tensors());
  read_blocks(a, tt, *model);
  read_recurrent(a, tt, *model);
  tt.check_all_used();
  read_provenance(m, *model);
  read_self_tests(m, *model);
  read_correction(m, *model);
  model->parameters = count_parameters(*model);
  prepare_model(*model);
  return model;
}

std::unique_ptr<Model> Model::load_file(const char* path) {
  auto io = [&](const std::string& msg) { return Error(DPMT_ERR_IO, msg); };
  const std::string p = path;
  struct stat st;
  if (::stat(path, &st) == 0 && !S_ISREG(st.st_mode)) throw io("model path '" + p + "' is not a regular file");
  std::FILE* f = std::fopen(path, "rb");
  if (!f) throw io("cannot open model file '" + p + "': " + std::strerror(errno));
  std::unique_ptr<std::FILE, int (*)(std::FILE*)> guard(f, std::fclose);
  if (std::fseek(f, 0, SEEK_END) != 0) throw io("cannot read model file '" + p + "'");
  const long len = std::ftell(f);
  if (len < 0) throw io("cannot read model file '" + p + "' (not a regular file?)");
  if (len == 0) bad("model file '" + p + "' is empty (0 bytes)");
  if (size_t(len) > Limits::kMaxFileBytes) bad("model file '" + p + "' is larger than 2 GiB");
  std::fseek(f, 0, SEEK_SET);
  // The file identifier first (a size-prefixed FlatBuffer: prefix, root offset, "DPMT"), so a
  // large file of another kind is refused without reading it.
  uint8_t head[12];
  const size_t nhead = std::fread(head, 1, sizeof head, f);
  if (nhead == sizeof head && std::memcmp(head + 8, "DPMT", 4) != 0)
    bad("'" + p + "' is not a dpmt model file (no DPMT file identifier at byte 8)");
  std::vector<uint8_t> buf(static_cast<size_t>(len));
  std::memcpy(buf.data(), head, nhead);
  if (nhead < buf.size() && std::fread(buf.data() + nhead, 1, buf.size() - nhead, f) != buf.size() - nhead)
    throw io("cannot read model file '" + p + "'");
  try {
    return load(buf.data(), buf.size());
  } catch (const Error& e) {
    throw Error(e.status, p + ": " + e.what());
  }
}

size_t Model::weight_bytes() const {
  size_t n = 0;
  auto add = [&n](const auto& v) { n += v.size() * sizeof(v[0]); };
  for (const ConvBlockW& b : blocks) {
    for (const auto* v : {&b.weight, &b.packed, &b.bias, &b.slope}) add(*v);
    add(b.packed_bf16);
  }
  for (const LstmW* l : {&encoder, &decoder})
    for (const auto* v : {&l->w_ih, &l->w_ih_t, &l->w_hh, &l->bias}) add(*v);
  for (const HeadsW* h : {&enc_heads, &dec_heads})
    for (const auto* v : {&h->hidden_w, &h->hidden_b, &h->xy_w, &h->xy_b, &h->z_w, &h->z_b, &h->rot_w, &h->rot_b,
                          &h->pos_w, &h->pos_b})
      add(*v);
  for_each_large_matrix(*this, [&](const Weights<float>&, int, int, bool, const StoredForms& s) {
    add(s.bf16);
    add(s.w16);
    add(s.w8);
    add(s.w8_scale);
  });
  return n;
}

int64_t Model::conv_macs() const {
  int64_t s = 0;
  for (const ConvBlockW& b : blocks) s += b.macs();
  return s;
}

int64_t Model::encoder_step_macs() const {
  const int64_t H = hidden();
  return 4 * H * (encoder.input + H) + enc_heads.macs(int(H));
}

int64_t Model::decoder_step_macs() const {
  const int64_t H = hidden();
  return 4 * H * (decoder.input + H) + dec_heads.macs(int(H));
}

}  // namespace dpmt::engine
