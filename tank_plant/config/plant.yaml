# The simulated plant node (tank_plant/plant). Units: m, m^3/s, s.
/**:
  ros__parameters:
    clock_mode: realtime          # realtime | accelerated | lockstep (read-only)
    real_time_factor: 10.0        # accelerated mode: sim seconds per wall second
    clock_step: 0.1               # accelerated mode: /clock resolution [s of sim time]
    initial_level: 0.4            # h(0) [m]
    initial_flow: -1.0            # inlet flow before the first command [m^3/s]; < 0: steady state k_v*sqrt(h(0))
    disturbance: 0.0              # unmeasured inlet-flow disturbance [m^3/s] ...
    disturbance_start: 0.0        # ... from this sim time on [s]
    disturbance_profile:          # plus a piecewise-constant disturbance [m^3/s] (read-only):
      times: [0.0]                #   breakpoints [s], strictly increasing
      values: [0.0]               #   values[i] from times[i] on (0 before times[0])
    noise_std: 0.0                # measurement noise [m]
    seed: 0                       # of the measurement noise
    command_sources: controller   # whose inlet_flow commands are applied: controller (this namespace's) | any (read-only)
    command_timeout: 6.0          # no command for this long [s] -> valve to failsafe_flow
    failsafe_flow: 0.0            # [m^3/s]; 0 closes the inlet
    stop_time: 0.0                # sim time [s] at which the plant stops and exits; 0 runs forever (read-only)
    lockstep:
      autostart: true             # lockstep, accelerated: start when a controller and an estimator are connected; false: wait for ~/start
      wait_for_subscribers: [""]  # node names that must subscribe to every plant topic first (e.g. ["recorder"])
      step_timeout: 1.0           # wall seconds to wait for the command of a sample before going on without it
