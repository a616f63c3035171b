"""acmpc: adaptive, provably stable centroidal MPC for legged robots carrying an unknown payload.

Importing the package is cheap and pure (no pybullet, no solver set-up).
The main pieces, one concept per module:

- `acmpc.contacts`    contact surfaces as data (a sole's corners, a point foot)
- `acmpc.model`       exact centroidal dynamics, RK4 and forward Euler
- `acmpc.robot`       robot parameters from the URDF through Pinocchio (humanoids, quadrupeds)
- `acmpc.planning`    the gait: footsteps, contact schedule, LIPM CoM reference; quadruped gaits (trot, crawl, pace, bound)
- `acmpc.adaptation`  the adaptive tracking law u_t, theta_hat
- `acmpc.attitude`    attitude feedback and the adaptive estimate of an unknown moment
- `acmpc.mpc`         the QP builder (one convex QP per tick)
- `acmpc.qp`          pluggable QP backends, one module each (qpsolvers and persistent solvers)
- `acmpc.controller`  the control tick with its fallback
- `acmpc.wbc`         the whole-body inverse-dynamics QP (contact forces -> joint torques)
- `acmpc.setup`       robot, plan, backend and controller of a scenario
- `acmpc.runner`      the one closed loop over a plant interface
- `acmpc.centroidal_sim`  the exact centroidal dynamics as a plant
  (the PyBullet plant is `acmpc_sims.pybullet_loop.PybulletPlant`)
- `acmpc.config`      TOML scenarios into validated dataclasses
"""

__version__ = "0.1.0"
