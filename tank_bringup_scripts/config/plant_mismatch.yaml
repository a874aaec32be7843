# A plant that differs from the design model of tank_plant/config/tank.yaml: valve coefficient
# k_v -15 % (0.075 -> 0.06375 m^2.5/s) and bottom radius R2 -10 % (0.4 -> 0.36 m). For the
# plant only (run/simulate --plant-params-file, scenario "mismatch"): tank.* parameters only.
# (k_v +15 % would make the paper's 1.6 m unreachable: k_v*sqrt(1.6) = 0.109 > q_max = 0.1 m^3/s.)
/**:
  ros__parameters:
    tank:
      valve_coefficient: 0.06375
      radius_bottom: 0.36
