# %% [markdown]
# # gensp_jax quickstart: one generalist or N specialists?
#
# Runs as a script (`python examples/quickstart.py`) or cell by cell in Jupyter / VS Code
# (the `# %%` markers; `jupytext --to notebook examples/quickstart.py` makes an .ipynb).
# It trains the seed lab (five scalar linear tasks with an exact LQR oracle), plots the
# generalist's and the specialists' regret J* - J against env steps, and renders a video of
# a MuJoCo (MJX) family's policies. `QUICKSTART_SCALE` (default 1.0) scales the training
# sizes; the tests run it at 0.02. Offscreen rendering: `MUJOCO_GL=egl` (default here) or
# `osmesa`.

# %%
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

if __name__ == "__main__":  # a script draws into files; a notebook inline
    matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import gensp_jax

SCALE = float(os.environ.get("QUICKSTART_SCALE", "1.0"))
OUT = os.environ.get("QUICKSTART_OUT", "runs/quickstart")
updates = lambda n, chunk: max(chunk, int(n * SCALE) // chunk * chunk)  # a multiple of the chunk size

# %% [markdown]
# ## 1. Train the seed lab in one call
# `gensp_jax.train` takes Hydra overrides (the same as `gensp-train`'s) and returns a `Result`
# in memory; the run directory is written too, so `gensp_jax.load(run_dir)` gets it back later.

# %%
lab = gensp_jax.train(["experiment=seed_lab", f"trainer.updates={updates(200, 20)}",
                       f"eval.episodes={max(64, int(4096 * SCALE))}", "run.progress=false"],
                      run_dir=os.path.join(OUT, "seed_lab"))
for pop in ("generalist", "specialists"):
    p = lab.report["populations"][pop]
    print(f"{pop:11s} mean J {p['mean']:.5f}  worst {p['worst']:.5f}  regret {p['regret_rel']:.3%}")

# %% [markdown]
# ## 2. Act, and plot regret against env steps
# `result.generalist.act(obs, task)` is the deployed policy (raw observations, task index);
# `result.curve(key)` gives one metrics column against env steps.

# %%
print("generalist's action at x = 0.5 on task 3:", np.asarray(lab.generalist.act(np.array([0.5]), 3)))

fig, ax = plt.subplots(figsize=(6, 3.5))
for pop in ("generalist", "specialists"):
    steps, regret = lab.curve(f"{pop}/regret")
    ax.plot(steps, np.clip(regret, 1e-6, None), label=pop)  # a noisy batch can dip below 0
ax.set(xscale="linear", yscale="log", xlabel="env steps", ylabel="training-batch regret J* - J",
       title="seed lab: regret while training")
ax.legend()
fig.tight_layout()
fig.savefig(os.path.join(OUT, "seed_lab_regret.png"))

# %% [markdown]
# ## 3. A MuJoCo family, rendered
# Four MJX pendulums of different masses, lengths and damping, swung up by differentiable
# rollouts through the physics; the video plays the trained generalist on each task side by
# side, with its return so far overlaid.

# %%
pendulum = gensp_jax.train(["experiment=pendulum", "family.n_tasks=4", f"trainer.updates={updates(300, 20)}",
                            f"family.horizon={max(20, int(100 * SCALE))}",
                            f"budget.episodes_per_task={max(4, int(32 * SCALE))}",
                            f"eval.episodes={max(16, int(256 * SCALE))}", "run.progress=false"],
                           run_dir=os.path.join(OUT, "pendulum"))
video = pendulum.render(population="generalist", episodes=1, out=os.path.join(OUT, "pendulum.mp4"))
print("wrote", video)
