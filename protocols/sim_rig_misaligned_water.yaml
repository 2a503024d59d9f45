# A water bath (1480 m/s) under a scanner that assumes 1540 m/s, and a probe clamped a few degrees and millimetres off its nominal pose, to
# measure `hil calibrate`: the in-plane rotation (about elevation, base y here) is -2.5 deg, the
# image plane is tilted by 2 deg about lateral and 3 deg about axial, and the probe sits 3 mm,
# 2.5 mm and 1.8 mm off in base x, y, z. Otherwise a copy of sim_rig_misaligned.yaml: the rig the speed estimator is measured on.
name: sim-misaligned-water
kind: sim
nominal_probe_pose_in_base: {translation_mm: [450.0, 0.0, 100.0], rotation_deg: [180.0, 0.0, 0.0]}
workspace_box_mm: {min_mm: [350.0, -60.0, 30.0], max_mm: [550.0, 60.0, 95.0]}
tool_rotation_deg: [180.0, 0.0, 0.0]
robot_limits: {max_speed_mm_s: 250, max_accel_mm_s2: 1500}
laser_limits: {wavelength_nm: [690, 950], prf_hz: [1, 20]}
sim:
  seed: 0
  sound_speed_m_s: 1480             # the medium: water at about 19 °C (Marczak 1997); the scanner never sees it
  assumed_sound_speed_m_s: 1540    # what the simulated Vantage sequence assumes and stamps in every header
  channel_snr_db: [-5, 2]          # drawn per frame; noise std = rms of the frame's signal / 10^(SNR/20)
  tip_diameter_mm: 1.5
  tip_amplitude: [0.9, 1.1]
  reflection_artifacts: {count: [0, 1], amplitude: [0.01, 0.5], bright_fraction: 0.05, bright_amplitude: [0.77, 1.05]}
  clutter: {count: [0, 0], amplitude: [0.05, 0.3], depth_above_tip_mm: [2, 15]}
  probe_pose_in_base: {translation_mm: [453.0, 2.5, 101.8], rotation_deg: [182.0, -2.5, 3.0]}
  scanner_lag_ms: 0
  robot_start_mm: [431.0, 0.0, 75.0]     # above the sweep start: the approach is a pure descent
  faults: []
