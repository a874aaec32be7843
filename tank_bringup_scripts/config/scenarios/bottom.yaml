# Scenario "bottom": from 1.6 m down to near the bottom of the tank, where the linear model
# (linearised at h_L = 0.4 m) is furthest from the tank. Each plateau is long enough to settle
# (offline: within 1 mm of 0.1 m 42 s after the step, of 0.05 m 26 s after it). Units: m, s.
/**:
  ros__parameters:
    scenario:
      description: "bottom: 1.6 -> 0.1 -> 0.05 m"
      initial_level: 1.6
      reference_times: [0.0, 50.0, 200.0]
      reference_levels: [1.6, 0.1, 0.05]
      duration: 300.0
