# SPDX-License-Identifier: Apache-2.0
"""Build step of the dpmt Python package (configuration in pyproject.toml): the version comes
from include/dpmt/dpmt.h (defined once), and the engine library built by scripts/build.sh
(or $DPMT_LIB) is copied into the package."""
import os
import re
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))
os.makedirs(os.path.join(HERE, "out"), exist_ok=True)  # setuptools' by-products go there (see below)


def version():
    with open(os.path.join(HERE, "include", "dpmt", "dpmt.h")) as f:
        text = f.read()
    parts = [re.search(rf"#define DPMT_VERSION_{p} (\d+)", text).group(1) for p in ("MAJOR", "MINOR", "PATCH")]
    return ".".join(parts)


class BuildWithLibrary(build_py):
    def run(self):
        super().run()
        lib = os.environ.get("DPMT_LIB") or os.path.join(HERE, "build", "libdpmt.so")
        if not os.path.exists(lib):
            raise SystemExit(f"dpmt: the engine library {lib} does not exist: run scripts/build.sh first "
                             f"(or set DPMT_LIB to a built libdpmt.so)")
        target = os.path.join(self.build_lib, "dpmt", "libdpmt.so")
        os.makedirs(os.path.dirname(target), exist_ok=True)
        shutil.copyfile(os.path.realpath(lib), target)


try:  # Debian's python3-wheel
    from wheel.bdist_wheel import bdist_wheel

    class PlatformWheel(bdist_wheel):
        """The wheel carries libdpmt.so, built for this platform: tag it so (py3-none-<platform>,
        as the binding is ctypes and needs no particular Python ABI), not as a pure wheel."""

        def finalize_options(self):
            super().finalize_options()
            self.root_is_pure = False

        def get_tag(self):
            return ("py3", "none", super().get_tag()[2])

    commands = {"build_py": BuildWithLibrary, "bdist_wheel": PlatformWheel}
except ImportError:
    commands = {"build_py": BuildWithLibrary}

# setuptools' own build folder goes to out/, not into the CMake build/ folder
setup(version=version(), cmdclass=commands,
      options={"build": {"build_base": os.path.join("out", "python-build")}, "egg_info": {"egg_base": "out"}})
