"""Benchmark of the tank MPC stack (``make bench`` runs :mod:`bench.run`).

Offline part (pure Python, no rclpy): solve time distributions of the NMPC and
the LMPC on the paper's closed loop and on random states, solution quality
against a tightly converged IPOPT reference, the same NMPC in do-mpc, estimator
update time and the growth of the solve time with the horizon. A ROS part may
add itself as :mod:`bench.ros_bench` (see :mod:`bench.run`).
"""
