"""acmpc: adaptive, provably stable centroidal MPC for legged robots carrying an unknown payload.

Importing the package is cheap and pure (no pybullet, no solver set-up).
The main pieces, one concept per module:

- `acmpc.model`       exact centroidal dynamics, RK4 and forward Euler
- `acmpc.robot`       robot parameters from the URDF through Pinocchio
- `acmpc.planning`    footsteps, contact schedule, LIPM CoM reference
- `acmpc.adaptation`  the adaptive tracking law u_t, theta_hat
- `acmpc.mpc`         the QP builder (one convex QP per tick)
- `acmpc.qp`          pluggable QP backends (qpsolvers and persistent solvers)
- `acmpc.controller`  the control tick with its fallback
- `acmpc.centroidal_sim`  the closed loop on the exact centroidal dynamics
- `acmpc.config`      TOML scenarios into validated dataclasses
"""

__version__ = "0.1.0"
