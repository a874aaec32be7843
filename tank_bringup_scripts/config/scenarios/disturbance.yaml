# Scenario "disturbance": the paper's reference with steps of an unmeasured inlet-flow
# disturbance of +-0.01 m^3/s during the plateaus, once the level has settled: +0.01 on
# the 1.6 m plateau (a -0.01 there would need 0.105 m^3/s > q_max), -0.01 on the last
# 0.4 m plateau, each for 50-60 s; 100 s longer than the paper's to see the last one out.
/**:
  ros__parameters:
    scenario:
      description: "disturbance: paper reference, inflow steps of +-0.01 m^3/s"
      duration: 500.0
      disturbance_profile:            # piecewise constant [m^3/s], added to scenario.disturbance
        times: [200.0, 250.0, 380.0, 440.0]
        values: [0.01, 0.0, -0.01, 0.0]
