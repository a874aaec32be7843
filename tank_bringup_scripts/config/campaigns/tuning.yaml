# Tuning grid (docs/robustness.md): input-rate weight Q_u x horizon N, over 50 plants with the
# robustness study's spread, NMPC and LMPC on the paper scenario.
# python -m tank_bringup_scripts.campaign tuning.yaml --out results/tuning
description: "tuning grid Q_u x N over 50 plants (k_v +-20 %, R2 +-10 %, noise 0-5 mm)"
modes: [nmpc, lmpc]
scenarios: [paper]
runs: 50
seed: 7
plant:
  k_v: {uniform: [-20, 20]}
  R2: {uniform: [-10, 10]}
noise: {uniform: [0.0, 0.005]}
grid:
  Q_u: [1, 10, 100, 1000]                # mpc.weight_input_rate [1/(m^3/s)^2]
  N: [5, 10, 20]                         # mpc.horizon [samples]
