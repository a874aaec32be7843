# The paper's scenario (SPEC section 5): start at steady state at 0.4 m, a reference
# step to 1.6 m at 50 s and back to 0.4 m at 300 s, 400 s in all. Units: m, s, m^3/s.
/**:
  ros__parameters:
    scenario:
      initial_level: 0.4                 # h(0) [m]; the initial flow is the steady state k_v*sqrt(h(0))
      reference_times: [0.0, 50.0, 300.0]  # breakpoints [s]; the level holds between them
      reference_levels: [0.4, 1.6, 0.4]    # [m]
      duration: 400.0                    # [s]
      disturbance: 0.0                   # unmeasured inlet-flow disturbance [m^3/s] ...
      disturbance_start: 0.0             # ... from this time on [s]
      disturbance_profile:               # plus a piecewise-constant disturbance [m^3/s]:
        times: [0.0]                     #   breakpoints [s], strictly increasing
        values: [0.0]                    #   values[i] from times[i] on (0 before times[0])
      noise_std: 0.0                     # measurement noise [m]
      seed: 0
      plant_parameters: ""               # tank.* parameter file of the plant only ("": the design model)
