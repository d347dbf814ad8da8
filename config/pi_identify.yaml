# Identification excitation and model size.
pi_identify:
  ros__parameters:
    frequency_hz: 1.0                  # decaying sinusoid, quasi-static for a 250 Hz stage
    cycles: 10
    final_amplitude_ratio: 0.5
    descent_s: 0.5
    n_play: 12                         # play operators, thresholds j * 140 V / 24
    n_deadzone: 6                      # dead-zone operators of the asymmetric part
