# Offset-free estimator (SPEC section 4). Units: m, m^3/s.
# Augmented state z = (level h [m], inlet-flow disturbance d [m^3/s]).
/**:
  ros__parameters:
    estimator:
      method: ekf                          # estimator of the nonlinear design model: ekf | mhe (read-only)
      mhe:                                 # moving-horizon estimator (SPEC section 7), with method: mhe
        window: 10                         # M [samples]: the last M + 1 measurements
        disturbance_max: 0.0               # |d| <= d_max [m^3/s]; 0: the tank's q_max
        arrival_cost: filter               # filter (EKF prediction and covariance) | smoothed
        max_iterations: 100                # IPOPT
        tolerance: 1.0e-10                 # IPOPT
      process_noise_level: 1.0e-6          # Q_w[0,0] [m^2]
      process_noise_disturbance: 1.0e-4    # Q_w[1,1] [(m^3/s)^2]
      measurement_noise: 1.0e-4            # R [m^2]
      initial_covariance_level: 1.0e-4     # P_0[0,0] [m^2]
      initial_covariance_disturbance: 1.0e-4  # P_0[1,1] [(m^3/s)^2]
      initial_disturbance: 0.0             # d_0 [m^3/s] if the flow before the first measurement is unknown;
                                           # else the one that makes that measurement a steady state
    measurement_margin: 0.0                # measurements outside [-margin, h_max + margin] [m] are rejected
    stale_after: 6.0                       # no good measurement for this long [s] -> estimate stale
    input_wait: 0.5                        # wall seconds a measurement waits for its sample's applied flow
    wait_for_subscribers: [""]             # node names that must subscribe to every estimator topic (e.g. ["recorder"])
    autostart: true                        # configure and activate at start (read-only; false: unconfigured until ros2 lifecycle set)
