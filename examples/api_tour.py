# %% [markdown]
# # robofmu from Python
# The same stages as the `robofmu` command, as functions that return results in memory.
# This file is the exported script of `examples/api_tour.ipynb` (the tests run it).

# %%
import os
import sys

import numpy as np

import robofmu

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "..", "out", "api_tour")
print("robofmu", robofmu.__version__)

# %% [markdown]
# ## 1. Your own model: export the DC motor and simulate it with fmpy

# %%
report = robofmu.export(os.path.join(HERE, "dc_motor.py"), out=os.path.join(OUT, "fmus"), step=1e-4)
print(report.splitlines()[0])
from fmpy import simulate_fmu  # noqa: E402

res = simulate_fmu(os.path.join(OUT, "fmus", "dc_motor.fmu"), stop_time=2.0, step_size=1e-4, output_interval=1e-2,
                   start_values={"V": 1.0})
print(f"w(2 s) = {res['w'][-1]:.6f} rad/s for V = 1 V")

# %% [markdown]
# ## 2. A scenario in memory: the PID loop, with a changed gain

# %%
pid = robofmu.run(os.path.join(HERE, "dc_motor_pid.toml"), set={"pid": {"Kp": 80.0}})
w = pid.get("motor.w")[:, 0]
print(f"PID loop: complete={pid.complete}, w(5 s) = {w[-1]:.5f} rad/s, units of motor.w: {pid.units['motor.w']}")
figures = pid.plot()  # matplotlib Figures, nothing written
print(f"{len(figures)} figures: {[f.get_suptitle() for f in figures]}")

# %% [markdown]
# ## 3. The paper's scenario for 5 s, written to a folder, and its metrics

# %%
paper = robofmu.run(os.path.join(HERE, "..", "scenarios", "paper.toml"), out=os.path.join(OUT, "paper"), stop_time=5.0)
for name, entry in paper.summary["controllers"].items():
    m = entry["metrics"]
    print(f"{name:12s} max|z1| over {m['windows']['steady_state']} s = {np.array(m['max_abs_z1_ss'])}")
print("files:", sorted(os.listdir(os.path.join(OUT, "paper")))[:4], "...")

# %% [markdown]
# ## 4. The monolithic reference of the same loop

# %%
ref = robofmu.reference("proposed", t_end=5.0)
m = ref.summary["controllers"]["proposed"]["metrics"]
print(f"reference    max|z1| over {m['windows']['steady_state']} s = {np.array(m['max_abs_z1_ss'])}")
