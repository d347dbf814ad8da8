# Feedforward compensation v = H^-1(u / K). The weights (pi.*) come from a file written by
# pi_identify or simulate (pass it with a second --params-file).
pi_compensator:
  ros__parameters:
    slew_rate_v_per_s: 0.0             # 0: no limit (V/s)
