# NMPC and LMPC of the conical tank (SPEC section 3). Units: m, m^3/s, s.
# Input bounds (tank.inlet_flow_min/max) and the sample time come from tank.yaml.
/**:
  ros__parameters:
    mpc:
      horizon: 10                     # N [samples]
      weight_tracking: 1.0            # Q_x [1/m^2]
      weight_input_rate: 100.0        # Q_u [1/(m^3/s)^2]
      input_rate_min: -0.01           # dq_min [m^3/s per sample]
      input_rate_max: 0.01            # dq_max [m^3/s per sample]
      level_min: 0.0                  # h_min [m]
      level_max: 2.0                  # h_max of the constraint [m] (<= tank.height)
      # Level bounds are soft (exact penalty): when they can be met the solution is the
      # hard-constrained one; when no input can meet them (e.g. an empty tank drained by
      # a disturbance) the controller still returns the least-violating input.
      level_slack_weight_linear: 1000.0     # rho_1 [1/m]
      level_slack_weight_quadratic: 100.0   # rho_2 [1/m^2]
    nmpc:
      solver: sqp                     # sqp (compiled SQP, N <= 40) | fatrop (long horizons) | ipopt; read-only
      max_iterations: 100             # capped so that a solve fits the time budget
      tolerance: 1.0e-10
      time_budget: 0.0                # longest a solve may take [s]; 0: sample_time/2
      solver_options: "{}"            # CasADi options of nmpc.solver's plugin, a YAML mapping in a string (docs/nmpc.md)
    lmpc:
      max_iterations: 20000
      tolerance: 1.0e-6               # ADMM tolerance; the solution is then polished (exact active set)
      solver_options: "{}"            # OSQP settings (LMPC and LTV), a YAML mapping in a string (docs/nmpc.md)
    mode: nmpc                        # nmpc | lmpc | ltv | manual, switch at run time: ros2 param set /tank/controller mode lmpc
    manual_flow: 0.0                  # the operator's flow in manual [m^3/s], within the valve's bounds; entering
                                      # manual without it sets it to the applied flow (the input holds)
    operator:                         # scheduled operator actions (a scenario's), applied at their samples;
      times: [0.0]                    # read-only. An empty mode is no action (ROS has no empty arrays).
      modes: [""]
      manual_flows: [0.0]
    estimate_timeout: 5.0             # an estimate older than this [s] is stale: safe input, ERROR
    estimate_wait: 0.5                # wall seconds a sample waits for its estimate
    wait_for_subscribers: [""]        # node names that must subscribe to every controller topic (e.g. ["recorder"])
    autostart: true                   # configure and activate at start (read-only; false: unconfigured until ros2 lifecycle set)
