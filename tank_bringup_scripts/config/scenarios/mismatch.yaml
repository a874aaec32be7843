# Scenario "mismatch": the paper's reference, with a plant whose tank differs from the design
# model of the controllers and the estimator (config/plant_mismatch.yaml: k_v -15 %, R2 -10 %).
/**:
  ros__parameters:
    scenario:
      description: "mismatch: paper reference, plant k_v -15 %, R2 -10 %"
      plant_parameters: plant_mismatch.yaml   # tank.* of the plant only; a name in this package's config/
