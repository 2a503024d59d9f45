# The default simulated rig with a bright reflection artifact in every frame (Table I's bright 5 %,
# amplitude 0.77-1.05, 1-15 mm from the tip): the hard case of the learned detector, for
# scripts/sweep_frames.py --rig (not a rig to run the study on).
name: sim-bright-reflection
kind: sim
nominal_probe_pose_in_base: {translation_mm: [450.0, 0.0, 100.0], rotation_deg: [180.0, 0.0, 0.0]}
workspace_box_mm: {min_mm: [350.0, -60.0, 30.0], max_mm: [550.0, 60.0, 95.0]}
tool_rotation_deg: [180.0, 0.0, 0.0]
robot_limits: {max_speed_mm_s: 250, max_accel_mm_s2: 1500}
laser_limits: {wavelength_nm: [690, 950], prf_hz: [1, 20]}
sim:
  seed: 0
  sound_speed_m_s: 1540
  channel_snr_db: [-5, 2]          # drawn per frame; noise std = rms of the frame's signal / 10^(SNR/20)
  tip_diameter_mm: 1.5
  tip_amplitude: [0.9, 1.1]
  reflection_artifacts: {count: [1, 1], amplitude: [0.01, 0.5], bright_fraction: 1.0, bright_amplitude: [0.77, 1.05]}
  clutter: {count: [0, 0], amplitude: [0.05, 0.3], depth_above_tip_mm: [2, 15]}
  probe_pose_in_base: {translation_mm: [450.6, -0.4, 100.3], rotation_deg: [180.4, -0.6, 0.8]}
  scanner_lag_ms: 0
  robot_start_mm: [431.0, 0.0, 75.0]     # above the sweep start: the approach is a pure descent
  faults: []
