# Scenario "paper": the paper's, as config/scenario.yaml defines it (SPEC section 5).
/**:
  ros__parameters:
    scenario:
      description: "paper: 0.4 -> 1.6 -> 0.4 m"
