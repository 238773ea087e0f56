// SPDX-License-Identifier: Apache-2.0
// All-or-nothing outputs (cli/atomic_output.h).
#include "cli/atomic_output.h"

#include <cerrno>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include <dirent.h>
#include <fcntl.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "cli/error.h"

namespace dpmt::cli {

bool file_exists(const std::string& path) {
  struct stat sb;
  return ::stat(path.c_str(), &sb) == 0;
}

bool is_directory(const std::string& path) {
  struct stat sb;
  return ::stat(path.c_str(), &sb) == 0 && S_ISDIR(sb.st_mode);
}

FileId file_id(const std::string& path) {
  struct stat sb;
  FileId id;
  if (::stat(path.c_str(), &sb) == 0) id = FileId{sb.st_dev, sb.st_ino, true};
  return id;
}

std::string canonical_output(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  const std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  char* real = ::realpath(dir.c_str(), nullptr);
  if (!real) fail(kExitFailure, "cannot write %s: directory %s: %s", path.c_str(), dir.c_str(), std::strerror(errno));
  std::string out = std::string(real) + "/" + base;
  std::free(real);
  return out;
}

void check_output(const std::string& what, const std::string& path, const NamedPaths& inputs) {
  if (path.empty()) fail(kExitUsage, "%s needs a path", what.c_str());
  if (path.back() == '/') fail(kExitFailure, "%s %s names a directory", what.c_str(), path.c_str());
  struct stat lsb;
  if (::lstat(path.c_str(), &lsb) != 0) return;
  if (S_ISLNK(lsb.st_mode))
    fail(kExitFailure, "%s %s is a symbolic link; refusing to replace it (name the file it points to)", what.c_str(),
         path.c_str());
  if (S_ISDIR(lsb.st_mode)) fail(kExitFailure, "%s %s is a directory", what.c_str(), path.c_str());
  if (!S_ISREG(lsb.st_mode))
    fail(kExitFailure, "%s %s is not a regular file (a device, FIFO or socket); refusing to replace it", what.c_str(),
         path.c_str());
  if (::access(path.c_str(), W_OK) != 0 || (lsb.st_mode & (S_IWUSR | S_IWGRP | S_IWOTH)) == 0)
    fail(kExitFailure, "%s %s is read-only; refusing to replace it", what.c_str(), path.c_str());
  for (const auto& in : inputs) {
    const FileId id = file_id(in.second);
    if (id.exists && id.dev == lsb.st_dev && id.ino == lsb.st_ino)
      fail(kExitUsage, "%s %s is the same file as the %s %s; refusing to overwrite an input", what.c_str(),
           path.c_str(), in.first.c_str(), in.second.c_str());
  }
}

// ------------------------------------------------------------------ temporaries and signals
namespace {

// The live temporaries, for the signal handler: fixed storage, so it is async-signal-safe.
constexpr int kMaxTemps = 8;
constexpr size_t kMaxPath = 4096;
struct TempSlot {
  char path[kMaxPath];
  volatile sig_atomic_t live;
  volatile sig_atomic_t is_dir;
};
TempSlot g_temps[kMaxTemps];
constexpr int kCleanupSignals[] = {SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGXFSZ};

// Removes a temporary directory and the files in it with system calls only (getdents64 and
// unlinkat: no allocation, safe in a signal handler).
void remove_dir_signal_safe(const char* path) {
  for (int pass = 0; pass < 8; ++pass) {  // entries removed while listing may hide others: list again
    const int fd = ::open(path, O_RDONLY | O_DIRECTORY | O_CLOEXEC);
    if (fd < 0) return;
    alignas(8) char buf[4096];
    long n;
    while ((n = ::syscall(SYS_getdents64, fd, buf, sizeof buf)) > 0)
      for (long off = 0; off < n;) {
        const char* rec = buf + off;
        unsigned short reclen;
        std::memcpy(&reclen, rec + 16, sizeof reclen);  // d_ino (8), d_off (8), d_reclen, d_type, d_name
        const char* name = rec + 19;
        if (std::strcmp(name, ".") && std::strcmp(name, "..")) ::unlinkat(fd, name, 0);
        off += reclen;
      }
    ::close(fd);
    if (::rmdir(path) == 0 || errno != ENOTEMPTY) return;
  }
}

extern "C" void remove_temps_and_reraise(int sig) {
  for (auto& t : g_temps) {
    if (!t.live) continue;
    if (t.is_dir) remove_dir_signal_safe(t.path);
    else ::unlink(t.path);
  }
  ::signal(sig, SIG_DFL);
  ::raise(sig);
}

void install_temp_cleanup() {
  static bool done = false;
  if (done) return;
  done = true;
  for (int sig : kCleanupSignals) {
    struct sigaction sa {};
    sa.sa_handler = remove_temps_and_reraise;
    sigemptyset(&sa.sa_mask);
    struct sigaction old {};
    ::sigaction(sig, nullptr, &old);
    if (old.sa_handler != SIG_IGN) ::sigaction(sig, &sa, nullptr);  // keep an inherited "ignore"
  }
}

// A free slot holding `tmpl` (a mkstemp/mkdtemp template, not yet live).
int claim_slot(const std::string& target, const std::string& tmpl, bool is_dir) {
  install_temp_cleanup();
  if (tmpl.size() >= kMaxPath) fail(kExitFailure, "output path %s is too long", target.c_str());
  for (int i = 0; i < kMaxTemps; ++i)
    if (!g_temps[i].live && !g_temps[i].path[0]) {
      std::memcpy(g_temps[i].path, tmpl.c_str(), tmpl.size() + 1);
      g_temps[i].is_dir = is_dir;
      return i;
    }
  fail(kExitFailure, "too many outputs");
}

void release_slot(int slot) {
  if (slot < 0) return;
  g_temps[slot].live = 0;
  g_temps[slot].path[0] = '\0';
}

// Holds the cleanup signals back while outputs are moved into place (they are delivered when
// it ends, after the commit or its roll-back), so a signal cannot split the commit.
class SignalHold {
 public:
  SignalHold() {
    sigset_t set;
    sigemptyset(&set);
    for (int sig : kCleanupSignals) sigaddset(&set, sig);
    ::sigprocmask(SIG_BLOCK, &set, &old_);
  }
  ~SignalHold() { ::sigprocmask(SIG_SETMASK, &old_, nullptr); }

 private:
  sigset_t old_;
};

mode_t current_umask() {
  const mode_t mask = ::umask(0);
  ::umask(mask);
  return mask;
}

// rename(2) that refuses to replace an existing target (EEXIST).
int rename_no_replace(const std::string& from, const std::string& to) {
#ifdef RENAME_NOREPLACE
  if (::renameat2(AT_FDCWD, from.c_str(), AT_FDCWD, to.c_str(), RENAME_NOREPLACE) == 0) return 0;
  if (errno != EINVAL && errno != ENOSYS) return -1;
#endif
  if (::link(from.c_str(), to.c_str()) != 0) return -1;  // a file system without RENAME_NOREPLACE
  return ::unlink(from.c_str());
}

bool empty_dir(const std::string& p) {
  DIR* d = ::opendir(p.c_str());
  if (!d) return false;
  bool empty = true;
  while (struct dirent* e = ::readdir(d))
    if (std::strcmp(e->d_name, ".") && std::strcmp(e->d_name, "..")) empty = false;
  ::closedir(d);
  return empty;
}

}  // namespace

// ------------------------------------------------------------------ files
OutputFile::OutputFile(const std::string& path) : path_(path) {
  slot_ = claim_slot(path, path + ".tmp.XXXXXX", false);
  const int fd = ::mkstemp(g_temps[slot_].path);  // O_EXCL: never follows or reuses a name
  if (fd < 0) {
    const int err = errno;
    release_slot(slot_);
    slot_ = -1;
    fail(kExitFailure, "cannot write %s: %s", path.c_str(), std::strerror(err));
  }
  g_temps[slot_].live = 1;
  tmp_ = g_temps[slot_].path;
  ::fchmod(fd, 0666 & ~current_umask());
  f_ = ::fdopen(fd, "wb");
  if (!f_) {
    const int err = errno;
    ::close(fd);
    fail(kExitFailure, "cannot write %s: %s", path.c_str(), std::strerror(err));  // the destructor removes it
  }
}

OutputFile::~OutputFile() {
  if (f_) std::fclose(f_);
  if (!tmp_.empty()) ::unlink(tmp_.c_str());
  release_slot(slot_);
}

void OutputFile::finish() {
  bool bad = std::fflush(f_) != 0 || std::ferror(f_) != 0;
  const int err = errno;
  bad = ::fsync(::fileno(f_)) != 0 || bad;
  bad = std::fclose(f_) != 0 || bad;
  f_ = nullptr;
  if (bad) fail(kExitFailure, "cannot write %s: %s", path_.c_str(), std::strerror(err ? err : EIO));
}

// ------------------------------------------------------------------ directories
OutputDir::OutputDir(const std::string& what, const std::string& path) : what_(what), path_(path) {
  while (path_.size() > 1 && path_.back() == '/') path_.pop_back();
  struct stat sb;
  if (::lstat(path_.c_str(), &sb) == 0) {
    if (S_ISLNK(sb.st_mode))
      fail(kExitFailure, "%s %s is a symbolic link; refusing to write through it (name the directory it points to)",
           what.c_str(), path.c_str());
    if (!S_ISDIR(sb.st_mode)) fail(kExitFailure, "%s %s exists and is not a directory", what.c_str(), path.c_str());
    if (!empty_dir(path_))
      fail(kExitFailure, "%s %s is not empty; give a new or empty directory (nothing is overwritten)", what.c_str(),
           path.c_str());
    if (::access(path_.c_str(), W_OK | X_OK) != 0)
      fail(kExitFailure, "%s %s is not writable", what.c_str(), path.c_str());
    existed_ = true;
  }
  slot_ = claim_slot(path, path_ + ".tmp.XXXXXX", true);
  if (!::mkdtemp(g_temps[slot_].path)) {
    const int err = errno;
    release_slot(slot_);
    slot_ = -1;
    fail(kExitFailure, "cannot create %s %s: %s", what.c_str(), path.c_str(), std::strerror(err));
  }
  g_temps[slot_].live = 1;
  tmp_ = g_temps[slot_].path;
  struct stat tb;
  const mode_t sgid = ::stat(tmp_.c_str(), &tb) == 0 ? (tb.st_mode & S_ISGID) : 0;
  if (existed_) {
    // Files created here get the target's group where it is set-group-ID, as they would there.
    if (sb.st_gid != tb.st_gid) ::chown(tmp_.c_str(), uid_t(-1), sb.st_gid);
    ::chmod(tmp_.c_str(), 0700 | (sb.st_mode & S_ISGID));
  } else {
    ::chmod(tmp_.c_str(), (0777 & ~current_umask()) | sgid);  // what mkdir(2) gives
  }
}

OutputDir::~OutputDir() {
  if (!(committed_ && !existed_)) {
    for (const auto& f : files_) ::unlink((tmp_ + "/" + f).c_str());
    ::rmdir(tmp_.c_str());
  }
  release_slot(slot_);
}

void OutputDir::write(const std::string& name, const std::string& bytes) {
  const std::string p = tmp_ + "/" + name;
  const int fd = ::open(p.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0666);
  if (fd >= 0) files_.push_back(name);
  bool ok = fd >= 0;
  for (size_t done = 0; ok && done < bytes.size();) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    ok = n > 0;
    if (ok) done += size_t(n);
  }
  const int err = errno;
  ok = ok && ::fsync(fd) == 0;
  if (fd >= 0) ok = ::close(fd) == 0 && ok;
  if (!ok)
    fail(kExitFailure, "cannot write %s %s/%s: %s", what_.c_str(), path_.c_str(), name.c_str(),
         std::strerror(err ? err : EIO));
}

void OutputDir::commit() {
  if (!existed_) {
    if (std::rename(tmp_.c_str(), path_.c_str()) != 0)
      fail(kExitFailure, "cannot create %s %s: %s", what_.c_str(), path_.c_str(), std::strerror(errno));
    g_temps[slot_].live = 0;  // nothing left under the temporary name
    committed_ = true;
    return;
  }
  for (const auto& f : files_) {
    if (rename_no_replace(tmp_ + "/" + f, path_ + "/" + f) != 0) {
      const int err = errno;
      uncommit();
      fail(kExitFailure, "cannot move %s into %s %s: %s", f.c_str(), what_.c_str(), path_.c_str(),
           std::strerror(err));
    }
    moved_.push_back(f);
  }
  committed_ = true;
}

void OutputDir::uncommit() {
  if (!existed_) {
    if (committed_ && std::rename(path_.c_str(), tmp_.c_str()) == 0) g_temps[slot_].live = 1;
  } else {
    for (const auto& f : moved_) std::rename((path_ + "/" + f).c_str(), (tmp_ + "/" + f).c_str());
    moved_.clear();
  }
  committed_ = false;
}

// ------------------------------------------------------------------ the commit
void commit_all(const std::vector<OutputFile*>& files, const std::vector<OutputDir*>& dirs) {
  for (OutputFile* f : files) f->finish();
  const SignalHold hold;
  struct Done {
    OutputFile* file;
    std::string backup;
  };
  std::vector<Done> done;
  size_t dirs_done = 0;
  auto roll_back = [&] {
    for (auto it = done.rbegin(); it != done.rend(); ++it) {
      if (!it->backup.empty()) ::rename(it->backup.c_str(), it->file->path_.c_str());
      else ::unlink(it->file->path_.c_str());
    }
    while (dirs_done > 0) dirs[--dirs_done]->uncommit();
  };
  try {
    for (OutputDir* d : dirs) {
      d->commit();
      ++dirs_done;
    }
  } catch (const Error&) {
    roll_back();
    throw;
  }
  const bool several = files.size() + dirs.size() > 1;
  for (OutputFile* f : files) {
    std::string backup;
    if (several && file_exists(f->path_)) {  // keep the old file until every rename succeeded
      backup = f->path_ + ".bak." + std::to_string(::getpid());
      ::unlink(backup.c_str());
      if (::link(f->path_.c_str(), backup.c_str()) != 0) backup.clear();
    }
    if (std::rename(f->tmp_.c_str(), f->path_.c_str()) != 0) {
      const int err = errno;
      if (!backup.empty()) ::unlink(backup.c_str());
      roll_back();
      fail(kExitFailure, "cannot replace %s: %s (no output was changed)", f->path_.c_str(), std::strerror(err));
    }
    g_temps[f->slot_].live = 0;
    f->tmp_.clear();
    done.push_back({f, backup});
  }
  for (const auto& d : done)
    if (!d.backup.empty()) ::unlink(d.backup.c_str());
}

}  // namespace dpmt::cli
