"""Control host (the workstation): EKF feature-velocity estimates, MPC (10 Hz), CBF-QP (30 Hz)."""
