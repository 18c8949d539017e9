"""Builds torchigd and its C++ extension torchigd._tracer (pybind11 + Embree 3).

The extension does not link libtorch: it exchanges numpy arrays only, so it
builds in seconds and is independent of the installed torch version.
"""
import glob
import os

from pybind11.setup_helpers import Pybind11Extension, build_ext
from setuptools import setup

EMBREE_INCLUDE = os.environ.get("EMBREE_INCLUDE", "/usr/include")
if not os.path.exists(os.path.join(EMBREE_INCLUDE, "embree3", "rtcore.h")):
    raise SystemExit(
        "Embree 3 headers not found under %s/embree3. On Debian: "
        "apt-get install -y libembree-dev (or run scripts/setup.sh)" % EMBREE_INCLUDE
    )

# Built where it runs (pip install -e . / scripts/setup.sh), so the machine's own vector units (FMA,
# AVX2) are used: the per-hit shading and the filter taps are arithmetic-bound. TORCHIGD_MARCH
# overrides (e.g. "x86-64" for a portable build).
march = os.environ.get("TORCHIGD_MARCH", "native")
# inline-unit-growth: GCC stops inlining in a file once it has grown by 40 % through inlining;
# integrator.cpp's packet loops are instantiated per use, and the backward's guided instances
# (depth_guide.h) pushed the forward's loop past that limit (it inlined less, 2-3 % slower on Spot).
extra = ["-O3", "-fno-math-errno", f"-march={march}", "--param", "inline-unit-growth=100", "-Wall", "-Wextra"]
sanitize = os.environ.get("TORCHIGD_SANITIZE")  # e.g. "address,undefined" for the sanitizer build
link_extra = []
if sanitize:
    extra = ["-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=" + sanitize]
    link_extra = ["-fsanitize=" + sanitize]

ext = Pybind11Extension(
    "torchigd._tracer",
    sorted(glob.glob("csrc/*.cpp")),
    include_dirs=[EMBREE_INCLUDE],
    libraries=["embree3", "pthread"],
    cxx_std=17,
    extra_compile_args=extra,
    extra_link_args=link_extra,
    depends=sorted(glob.glob("csrc/*.h")),
)

setup(ext_modules=[ext], cmdclass={"build_ext": build_ext})
