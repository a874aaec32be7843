# Scenario "noise": the paper's reference with a noisy level sensor (Gaussian, fixed seed).
/**:
  ros__parameters:
    scenario:
      description: "noise: paper reference, 5 mm measurement noise"
      noise_std: 0.005      # [m]
      seed: 1
