# The conical tank: the one source of truth for its physics and sampling.
# Loaded by every node (ros2 run ... --ros-args --params-file tank.yaml) and by the
# pure-Python core (tank_plant.params.load_tank_parameters), so both use the same numbers.
# Units: SI (m, m^2.5/s, m^3/s, s).
/**:
  ros__parameters:
    tank:
      valve_coefficient: 0.075      # k_v [m^2.5/s], q_out = k_v*sqrt(h)
      height: 2.0                   # h_max [m], the tank overflows above it
      radius_top: 1.0               # R1 [m], radius at h = h_max
      radius_bottom: 0.4            # R2 [m], radius at h = 0
      inlet_flow_min: 0.0           # q_min [m^3/s]
      inlet_flow_max: 0.1           # q_max [m^3/s]
      linearisation_level: 0.4      # h_L [m]; q_L = k_v*sqrt(h_L) is derived, never set
    sample_time: 2.0                # T_s [s]
