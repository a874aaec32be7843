# Scenario "identification": an excitation experiment for python -m tank_bringup_scripts.identify.
# Reference steps across the tank's height (0.3 to 1.8 m: the area's growth with the level
# separates R2 from R1 and k_v) every 100 s, some up, some down, of different sizes, so that
# every flow between the bounds is applied and the level spans its range; 1200 s in all. The
# NMPC keeps the flow within its bounds and rate limits. With 1 mm noise as a level sensor has.
/**:
  ros__parameters:
    scenario:
      description: "identification: steps across 0.3-1.8 m every 100 s, 1 mm noise, 1200 s"
      initial_level: 0.4
      reference_times: [0.0, 60.0, 160.0, 260.0, 360.0, 460.0, 560.0, 660.0, 760.0, 860.0, 960.0, 1060.0]
      reference_levels: [0.4, 1.2, 0.6, 1.7, 0.9, 0.3, 1.5, 0.5, 1.0, 1.8, 0.7, 1.3]
      duration: 1200.0
      noise_std: 0.001
      seed: 7
