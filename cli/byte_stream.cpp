// SPDX-License-Identifier: Apache-2.0
// Byte sources for the stack reader (cli/byte_stream.h).
#include "cli/byte_stream.h"

#include <algorithm>
#include <cerrno>
#include <cstring>

#include "cli/error.h"

namespace dpmt::cli {

FileRaw::FileRaw(const std::string& path, const std::string& name) : name_(name) {
  f_ = std::fopen(path.c_str(), "rb");
  if (!f_) fail(kExitFailure, "cannot open %s: %s", name.c_str(), std::strerror(errno));
}

FileRaw::~FileRaw() {
  if (f_) std::fclose(f_);
}

size_t FileRaw::read(uint8_t* dst, size_t n) {
  const size_t got = std::fread(dst, 1, n, f_);
  if (got < n && std::ferror(f_)) fail(kExitFailure, "cannot read %s: %s", name_.c_str(), std::strerror(errno));
  return got;
}

size_t MemRaw::read(uint8_t* dst, size_t n) {
  const size_t k = std::min(n, n_ - pos_);
  if (k) std::memcpy(dst, p_ + pos_, k);
  pos_ += k;
  return k;
}

bool is_gzip_file(const std::string& path) {
  uint8_t magic[2] = {0, 0};
  FileRaw probe(path, path);
  return probe.read(magic, 2) == 2 && magic[0] == 0x1f && magic[1] == 0x8b;
}

Input::Input(Raw& raw, bool gz, std::string name) : raw_(raw), gz_(gz), name_(std::move(name)) {
  if (gz_) {
    std::memset(&zs_, 0, sizeof zs_);
    if (inflateInit2(&zs_, 16 + MAX_WBITS) != Z_OK) fail(kExitFailure, "cannot start zlib for %s", name_.c_str());
    zinit_ = true;
  }
}

Input::~Input() {
  if (zinit_) inflateEnd(&zs_);
}

size_t Input::read(uint8_t* dst, size_t n) {
  size_t got = 0;
  if (!gz_) {
    while (got < n) {
      const size_t k = raw_.read(dst + got, n - got);
      if (!k) break;
      got += k;
    }
    consumed_ += got;
    return got;
  }
  zs_.next_out = dst;
  zs_.avail_out = uInt(std::min<size_t>(n, 1u << 30));
  while (zs_.avail_out > 0) {
    if (zs_.avail_in == 0 && !raw_end_) refill();
    if (member_done_) {
      if (zs_.avail_in == 0) break;  // the end of the last member
      if (zs_.next_in[0] == 0) {  // zero padding after the last member (tape blocking; gzip accepts it)
        skip_zero_padding();
        if (zs_.avail_in == 0) break;
      }
      if (inflateReset(&zs_) != Z_OK) fail(kExitFailure, "cannot restart zlib for %s", name_.c_str());
      member_done_ = false;
    }
    if (zs_.avail_in == 0 && raw_end_)
      fail(kExitFailure, "%s: the gzip stream is truncated (it ends inside compressed data)", name_.c_str());
    const int rc = inflate(&zs_, Z_NO_FLUSH);
    if (rc == Z_STREAM_END) {
      member_done_ = true;
    } else if (rc == Z_BUF_ERROR) {
      if (zs_.avail_in == 0 && raw_end_)
        fail(kExitFailure, "%s: the gzip stream is truncated (it ends inside compressed data)", name_.c_str());
    } else if (rc != Z_OK) {
      fail(kExitFailure, "%s: corrupt gzip data (%s)", name_.c_str(), zs_.msg ? zs_.msg : "zlib error");
    }
  }
  got = n - zs_.avail_out;
  consumed_ += got;
  return got;
}

void Input::skip(uint64_t n) {
  uint8_t buf[16384];
  while (n > 0) {
    const size_t want = size_t(std::min<uint64_t>(n, sizeof buf));
    const size_t k = read(buf, want);
    if (k < want) fail(kExitFailure, "%s is truncated: it ends before the image data (vox_offset)", name_.c_str());
    n -= k;
  }
}

void Input::finish() {
  if (!gz_) return;
  uint8_t buf[16384];
  while (read(buf, sizeof buf) == sizeof buf) {
  }
}

void Input::refill() {
  const size_t k = raw_.read(inbuf_, sizeof inbuf_);
  if (k == 0) raw_end_ = true;
  zs_.next_in = inbuf_;
  zs_.avail_in = uInt(k);
}

void Input::skip_zero_padding() {
  for (;;) {
    while (zs_.avail_in > 0 && zs_.next_in[0] == 0) ++zs_.next_in, --zs_.avail_in;
    if (zs_.avail_in > 0) fail(kExitFailure, "%s: unexpected bytes after zero padding at the end of the gzip stream", name_.c_str());
    if (raw_end_) return;
    refill();
    if (zs_.avail_in == 0) return;
  }
}

}  // namespace dpmt::cli
