"""Solver benchmarks for acmpc (not part of the installed library).

- `acmpc_solvers.bench`: the backend comparison (`acmpc bench` / `python -m acmpc_solvers.bench`):
  recorded MPC QPs, the external mpc_qpbenchmark set, closed loop, horizon scaling
  and the nonlinear reference; writes ``out/bench/{report.md,results.csv,*.png}``.
- `acmpc_solvers.nlp_reference`: the MPC's nonlinear program (no linearisation) in
  CasADi + IPOPT, compared with the one-QP-per-tick and SQP solutions.
- `acmpc_solvers.bench_tick`: the older closed-loop tick benchmark (`make bench`).
"""
