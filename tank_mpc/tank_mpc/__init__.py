"""Model predictive control of the conical tank: NMPC (CasADi) and LMPC (OSQP), no rclpy."""
