# Robustness study (docs/robustness.md): 1000 plants around the design model, each with its own
# measurement noise, controlled by the NMPC, the LMPC and the LTV MPC on the paper scenario.
# python -m tank_bringup_scripts.campaign robustness.yaml --out results/robustness
description: "1000 plants: k_v +-20 %, R2 +-10 %, noise 0-5 mm; NMPC, LMPC, LTV; paper scenario"
modes: [nmpc, lmpc, ltv]
scenarios: [paper]
runs: 1000
seed: 2026
plant:                                   # [% of the nominal value, tank_plant/config/tank.yaml]
  k_v: {uniform: [-20, 20]}
  R2: {uniform: [-10, 10]}
noise: {uniform: [0.0, 0.005]}           # measurement noise standard deviation [m]
