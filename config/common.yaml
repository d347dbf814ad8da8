# Parameters shared by every node of the stage (ROS 2 params file; `/**` applies to all nodes).
/**:
  ros__parameters:
    control_rate_hz: 1000.0            # control loop rate (Hz); lockstep sample period 1 ms
    v_min_v: -20.0                     # P-615 drive range, lower end (V) - datasheet
    v_max_v: 120.0                     # P-615 drive range, upper end (V) - datasheet
    v_home_v: 10.0                     # voltage after power-up homing (V), see README
    nominal_stiffness_n_per_m: 1.75e+5 # K the controller and compensator assume (12.5 % low)
    f_p2f_n: 0.015                     # position -> force switching threshold (N), paper III.C
