"""The examples run and do what they say (short versions)."""
import os
import subprocess
import sys


EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
sys.path.insert(0, EXAMPLES)


def test_pose_fit_short_run_converges(tmp_path):
    import pose_fit

    res = pose_fit.main(["--iters", "60", "--size", "64", "--spp", "8", "--quiet", "--out", str(tmp_path)])
    h = res["history"]
    assert h[0, 1] > 0.1 and h[0, 2] > 10  # started 20% / 20 degrees off
    assert h[-1, 1] < 0.02 and h[-1, 2] < 2.0
    assert (tmp_path / "pose_fit.png").stat().st_size > 1000
    assert (tmp_path / "pose_fit_curves.png").stat().st_size > 1000


def test_pose_fit_in_front_of_a_wall_converges_with_auto_terms(tmp_path):
    import pose_fit

    res = pose_fit.main(["--wall", "--iters", "60", "--size", "64", "--spp", "8", "--quiet", "--out", str(tmp_path)])
    h = res["history"]
    assert res["mode"] == "bunny object (wall)"
    assert h[0, 1] > 0.1 and h[0, 2] > 10
    assert h[-1, 1] < 0.02 and h[-1, 2] < 2.0


def test_spot_demo_converges_with_levenberg_marquardt(tmp_path):
    """Issue 12's demo: the textured Spot under three lights, 30 degrees and 20% of its size off."""
    import pose_fit

    res = pose_fit.main(["--spot", "--solver", "lm", "--size", "64", "--spp", "8", "--target-spp", "64", "--quiet",
                         "--out", str(tmp_path)])
    h = res["history"]
    assert h[0, 2] > 20 and len(h) <= 30
    assert h[-1, 1] < 0.005 and h[-1, 2] < 0.5, h[-1]


def test_silhouette_and_depth_fits_converge(tmp_path):
    """Issue 13's examples: a mask-only fit from 30 degrees, and rgb + depth."""
    import pose_fit

    for flags in (["--mask"], ["--depth"]):
        res = pose_fit.main(flags + ["--solver", "lm", "--iters", "20", "--size", "64", "--spp", "8", "--target-spp",
                                     "64", "--quiet", "--out", str(tmp_path)])
        h = res["history"]
        # from 30 degrees; at 8 spp the fit's floor is the estimate's noise (0.1-0.55 degrees over
        # perturbation seeds), so the rotation bound is 1 degree: convergence, not a noise level
        assert h[-1, 1] < 0.005 and h[-1, 2] < 1.0, (flags, h[-1])


def test_pose_fit_prints_final_line(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(EXAMPLES, "pose_fit.py"), "--iters", "5", "--size", "32",
                          "--spp", "2", "--target-spp", "4", "--quiet", "--out", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    last = out.stdout.strip().splitlines()[-1]
    assert last.startswith("final: translation_error=") and "rotation_error_deg=" in last


def test_render_bunny(tmp_path):
    subprocess.run([sys.executable, os.path.join(EXAMPLES, "render_bunny.py"), "--size", "32", "--spp", "2",
                    "--out", str(tmp_path)], check=True, capture_output=True)
    import torchigd

    img = torchigd.io.read_exr(tmp_path / "bunny.exr")
    assert img.shape == (32, 32, 3) and img.max() > 0
    assert (tmp_path / "bunny.png").exists()


def test_gradient_image_example(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(EXAMPLES, "gradient_image.py"), "--size", "32", "--spp", "16",
                          "--fd-spp", "64", "--out", str(tmp_path)], capture_output=True, text=True, check=True)
    assert "relative L1 error" in out.stdout
    for name in ("gradient_image.png", "gradient_ours.exr", "gradient_fd.exr", "gradient_diff.exr"):
        assert (tmp_path / name).exists()


def test_readme_snippet_runs_and_fits():
    """The README's code block, as written, recovers the rotation it hides."""
    readme = open(os.path.join(EXAMPLES, "..", "README.md")).read()
    code = readme.split("```python", 1)[1].split("```", 1)[0]
    cwd = os.getcwd()
    os.chdir(os.path.join(EXAMPLES, ".."))
    try:
        scope = {}
        exec(compile(code, "README.md", "exec"), scope)
    finally:
        os.chdir(cwd)
    r = scope["r"].detach()
    assert abs(float(r[1]) - 0.3) < 0.03 and float(r.norm()) < 0.35
