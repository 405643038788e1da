# %% [markdown]
# # Painting with a product of policies in joint space and two end-effector spaces
#
# A tutorial that runs top to bottom (`python notebooks/02_painting_product_of_policies.py`, or
# open it as a notebook with jupytext). It generates painting demonstrations in the Drake scene
# (the brush dips in a fixed container, then wipes a box whose pose changes), builds the product
# of three time-dependent policies (joint space, tool pose in the world, tool pose in the box
# frame), fits it by behaviour cloning, trains it adversarially for a few iterations, and runs it
# on the Panda at a box pose no demonstration had. `TUTORIAL_ITERATIONS` sets the adversarial
# iterations (3 by default; `gamp-drake painting` runs the full experiment).

# %%
import os

import numpy as np
import torch

from gamp_drake.data.painting import NOMINAL_BOX, box_context, build_painting_dataset
from gamp_drake.dynamics import DoubleIntegrator, DynamicsParameters, FixedParameterSets, GaussianInitialState
from gamp_drake.systems.painting import final_box_poses, final_pose_bd, painting_task_maps
from gamp_drake.policies import TimeProductOfPolicies
from gamp_drake.systems.painting import execute_painting
from gamp_drake.training import Algorithm1Config, ProductTrajectoryGenerator, RobustTrainer, fit_behaviour_cloning

iterations = int(os.environ.get("TUTORIAL_ITERATIONS", "3"))
torch.manual_seed(0)

# %% [markdown]
# ## Demonstrations: state [q, q̇] (14), command q̈ (7), the box pose as a 12-D context

# %%
demos = build_painting_dataset(7, seed=0)
print(demos.state.shape, demos.control.shape, demos.context.shape, demos.dt)

# %% [markdown]
# ## The product: one eq.-(15) expert per task space, fused for acceleration control

# %%
maps = painting_task_maps()  # IdentityMap(7), PoseMap (world), PoseMap (box frame)
policy = TimeProductOfPolicies.from_demonstrations(maps, demos, n_basis=20, kp_init=50.0, kp_max=400.0,
                                                   kv_max=40.0, full_noise=False)
nll = fit_behaviour_cloning(policy, demos, iterations=300, learning_rate=0.05)
print(f"behaviour cloning: NLL per step {nll[0]:.1f} → {nll[-1]:.2f}")
with torch.no_grad():
    for name, expert in zip(("joint", "world pose", "box pose"), policy.experts):
        std = expert.terms(np.array([0.3, 0.75]))[-1]
        print(f"{name:>10}: noise std at the dip {std[0].mean():.2f}, during the wiping {std[1].mean():.2f}")

# %% [markdown]
# ## Adversarial training (Algorithm 1) with one Gaussian per time step and task space (eq. 6)

# %%
dynamics = DoubleIntegrator(7, demos.dt)
initial = GaussianInitialState.fit(demos)
generator = ProductTrajectoryGenerator(policy, dynamics, initial, demos.n_steps, demos.context)
trainer = RobustTrainer(policy, dynamics, initial, FixedParameterSets([DynamicsParameters()]), demos,
                        Algorithm1Config(n_dynamics=1, n_samples=10, learning_rate=0.001, q_data_shrinkage=0.3),
                        generator=generator)
print("discriminator blocks (per task space):", trainer.q_data.blocks)
trainer.train(iterations=iterations, progress=False)
print("losses", np.round(trainer.history["loss"], 2))

# %% [markdown]
# ## On the Panda, at a box pose 6 cm and 0.3 rad away from the nominal one

# %%
pose = np.array(NOMINAL_BOX) + [0.04, -0.04, 0.0, 0.0, 0.0, 0.3]
context = box_context(pose)
runs = execute_painting(policy, context, seeds=[0, 1, 2], duration=demos.n_steps * demos.dt)
print("failures:", [r.failure for r in runs])
final = final_box_poses(np.stack([r.state for r in runs]), np.repeat(context[None], len(runs), 0))
reference = final_box_poses(demos.state, demos.context)
print("final tool position in the box frame (mm): demos", np.round(reference[:, :3].mean(0) * 1000, 1),
      "executions", np.round(final[:, :3].mean(0) * 1000, 1))
print(f"BD of the final poses: {final_pose_bd(reference, final, (4e-6, 1e-4)):.2f}")
