// SPDX-License-Identifier: Apache-2.0
// All-or-nothing outputs (cli/README.md, "Nothing lost"). Every output of a run, files and
// export directories alike, is written under a temporary name beside its target, and
// commit_all() moves them all into place or none: a failure, a signal or a resource limit
// before or during the commit leaves every target as it was, and the temporaries are removed
// on every exit the process controls (errors through destructors; SIGINT, SIGTERM, SIGHUP,
// SIGQUIT and SIGXFSZ through a handler that removes them and then lets the signal take its
// default course).
#pragma once
#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include <sys/types.h>

namespace dpmt::cli {

bool file_exists(const std::string& path);
bool is_directory(const std::string& path);

// Device and inode of an existing file (exists false otherwise).
struct FileId {
  dev_t dev = 0;
  ino_t ino = 0;
  bool exists = false;
};
FileId file_id(const std::string& path);

// `path` with its directory resolved (the file itself need not exist), so that two spellings of
// one output path compare equal.
std::string canonical_output(const std::string& path);

// (option, path) of each file a run reads: an output must not be one of them.
using NamedPaths = std::vector<std::pair<std::string, std::string>>;

// Refuses (Error) an output file path that would replace something it must not: an input (same
// device and inode), a directory, a symbolic link, a device, FIFO or socket, or a read-only file.
void check_output(const std::string& what, const std::string& path, const NamedPaths& inputs);

class OutputFile;
class OutputDir;
void commit_all(const std::vector<OutputFile*>& files, const std::vector<OutputDir*>& dirs);

// A file written under PATH.tmp.XXXXXX (created exclusively, beside the target).
class OutputFile {
 public:
  explicit OutputFile(const std::string& path);
  ~OutputFile();
  OutputFile(const OutputFile&) = delete;
  OutputFile& operator=(const OutputFile&) = delete;
  FILE* file() { return f_; }
  const std::string& path() const { return path_; }

 private:
  friend void commit_all(const std::vector<OutputFile*>&, const std::vector<OutputDir*>&);
  void finish();  // flush, sync and close; an error names the target
  std::string path_, tmp_;
  FILE* f_ = nullptr;
  int slot_ = -1;
};

// A directory of files written under DIR.tmp.XXXXXX beside the target. The target must not
// exist, or be an empty directory; an existing directory is kept as it is (its mode, owner,
// group and inode) and receives the files at the commit, which are created with its group
// where it is set-group-ID. A new directory gets the mode mkdir(2) would give it.
class OutputDir {
 public:
  OutputDir(const std::string& what, const std::string& path);
  ~OutputDir();
  OutputDir(const OutputDir&) = delete;
  OutputDir& operator=(const OutputDir&) = delete;
  void write(const std::string& name, const std::string& bytes);  // the file, synced
  size_t count() const { return files_.size(); }
  const std::string& path() const { return path_; }

 private:
  friend void commit_all(const std::vector<OutputFile*>&, const std::vector<OutputDir*>&);
  void commit();     // into place; throws Error, leaving the target as it was
  void uncommit();   // after a later output failed: the target as it was before commit()
  std::string what_, path_, tmp_;
  std::vector<std::string> files_, moved_;
  bool existed_ = false, committed_ = false;
  int slot_ = -1;
};

// Every output into place, or none: the files are synced first, then (with the handled signals
// held back until it is over) the directories and the files are moved into place; if a step
// fails, those already moved are taken back, replaced files restored from hard-link backups,
// and the Error names the output that failed.
void commit_all(const std::vector<OutputFile*>& files, const std::vector<OutputDir*>& dirs);

}  // namespace dpmt::cli
