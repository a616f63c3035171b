"""Solver benchmarks for acmpc (not part of the installed library).

- `solvers.bench`: the backend comparison (`acmpc bench` / `python -m solvers.bench`):
  recorded MPC QPs, the external mpc_qpbenchmark set, closed loop, horizon scaling
  and the nonlinear reference; writes ``out/bench/{report.md,results.csv,*.png}``.
- `solvers.nlp_reference`: the MPC's nonlinear program (no linearisation) in
  CasADi + IPOPT, compared with the one-QP-per-tick and SQP solutions.
- `solvers.bench_tick`: the older closed-loop tick benchmark (`make bench`).
"""
