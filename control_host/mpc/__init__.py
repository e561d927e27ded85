"""The high-level MPC (19): problem, Gauss-Newton SQP, dual certificates, hot-started QP, warm start, runner."""
