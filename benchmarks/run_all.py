"""Runs every benchmark in this folder, one after the other (make bench)."""
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = ["speed.py", "torch_threads.py", "feature_cost.py", "solver.py", "gradient_cost.py", "sampler_noise.py", "vs_mitsuba.py", "boundary_cost.py",
           "primary_guide.py"]

if __name__ == "__main__":
    for script in SCRIPTS:
        print(f"\n=== {script}", flush=True)
        subprocess.run([sys.executable, os.path.join(HERE, script), *sys.argv[1:]], check=True, cwd=HERE)
