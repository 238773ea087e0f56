// SPDX-License-Identifier: Apache-2.0
// Byte sources for the stack reader (cli/nifti_stack.cpp): a file or a memory buffer, and the
// decoded stream over either: the raw bytes, or their gzip decompression (any number of
// members, each with its CRC-32 and length checked by zlib). Errors are cli::Error naming the
// file.
#pragma once
#include <cstdint>
#include <cstdio>
#include <string>

#include <zlib.h>

namespace dpmt::cli {

// Raw bytes of a file or of a memory buffer.
class Raw {
 public:
  virtual ~Raw() = default;
  virtual size_t read(uint8_t* dst, size_t n) = 0;  // 0 at the end
};

class FileRaw : public Raw {
 public:
  FileRaw(const std::string& path, const std::string& name);
  ~FileRaw() override;
  FileRaw(const FileRaw&) = delete;
  FileRaw& operator=(const FileRaw&) = delete;
  size_t read(uint8_t* dst, size_t n) override;

 private:
  std::FILE* f_ = nullptr;
  std::string name_;
};

class MemRaw : public Raw {
 public:
  MemRaw(const uint8_t* p, size_t n) : p_(p), n_(n) {}
  size_t read(uint8_t* dst, size_t n) override;

 private:
  const uint8_t* p_;
  size_t n_, pos_ = 0;
};

// Whether the file starts with the gzip magic bytes.
bool is_gzip_file(const std::string& path);

// The decoded byte stream of a Raw source (gz: gzip-compressed).
class Input {
 public:
  Input(Raw& raw, bool gz, std::string name);
  ~Input();
  Input(const Input&) = delete;
  Input& operator=(const Input&) = delete;

  // Up to n bytes; fewer only at the end of the stream.
  size_t read(uint8_t* dst, size_t n);
  // Skips n bytes (an Error when the stream ends first).
  void skip(uint64_t n);
  // Reads what is left: a gzip stream is decoded to its end, which checks every member's
  // CRC-32 and length. Bytes after the image data in a plain file are allowed (NIfTI permits
  // them) and not read.
  void finish();
  uint64_t consumed() const { return consumed_; }

 private:
  void refill();
  void skip_zero_padding();

  Raw& raw_;
  bool gz_;
  std::string name_;
  z_stream zs_;
  bool zinit_ = false, raw_end_ = false, member_done_ = false;
  uint8_t inbuf_[65536];
  uint64_t consumed_ = 0;
};

}  // namespace dpmt::cli
