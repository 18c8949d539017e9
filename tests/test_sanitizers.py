"""The C++ boundary under AddressSanitizer and UndefinedBehaviorSanitizer:
a separate build of the extension (TORCHIGD_SANITIZE=address,undefined)
driven through every entry point by tests/sanitizer_driver.py."""
import glob
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _runtime(name):
    out = subprocess.run(["gcc", f"-print-file-name={name}"], capture_output=True, text=True).stdout.strip()
    return out if os.path.isabs(out) and os.path.exists(out) else None


@pytest.mark.slow
def test_boundary_is_clean_under_asan_and_ubsan(tmp_path):
    asan, ubsan = _runtime("libasan.so"), _runtime("libubsan.so")
    if not (asan and ubsan and shutil.which("gcc")):
        pytest.fail("gcc's libasan/libubsan are missing: install gcc (they ship with it on Debian)")
    env = dict(os.environ, TORCHIGD_SANITIZE="address,undefined")
    subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--build-lib", str(tmp_path / "lib"),
                    "--build-temp", str(tmp_path / "tmp")], cwd=ROOT, env=env, check=True, capture_output=True)
    so = glob.glob(str(tmp_path / "lib" / "torchigd" / "_tracer*.so"))[0]
    run_env = dict(os.environ, LD_PRELOAD=f"{asan}:{ubsan}",
                   ASAN_OPTIONS="detect_leaks=0:abort_on_error=1:halt_on_error=1",
                   UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1")
    out = subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), "sanitizer_driver.py"), so],
                         env=run_env, capture_output=True, text=True, timeout=600)
    report = out.stdout + out.stderr
    assert out.returncode == 0, report[-4000:]
    assert "ERROR: AddressSanitizer" not in report and "runtime error:" not in report, report[-4000:]
    assert "sanitizer driver: ok" in out.stdout
