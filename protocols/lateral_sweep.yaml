# The study's experiment (Sections II-C and III): seven back-and-forth translations of the tool
# tip, 38 mm each way along the probe's lateral axis at 9 mm/s, centred at 40 mm depth, with the
# laser at 10 Hz and 750 nm. The path is planned in the probe frame and moved into the robot's
# base frame with the calibration in force (or the rig's nominal probe pose).
name: lateral_sweep
description: 7 back-and-forth lateral sweeps of 38 mm at 9 mm/s, 40 mm deep, 10 Hz / 750 nm
laser:
  prf_hz: 10
  wavelength_nm: 750
sweep:
  centre_mm: [0.0, 0.0, 40.0]     # probe frame: lateral, elevation, axial
  axis: lateral
  length_mm: 38
  speed_mm_s: 9
  accel_mm_s2: 500
  cycles: 7                       # 14 legs
  lead_in_s: 0.6                  # emission starts this long before the first leg, so the validity window is full
approach:
  speed_mm_s: 50
  accel_mm_s2: 500
tracking:
  detector: amplitude_aware       # the study's learned detector; `das` in lateral_sweep_das.yaml
  precision: auto                 # the network's arithmetic: bfloat16 where the CPU has it natively, else float32
  selection: {score_weight: 0.4, amplitude_weight: 0.6}
  validity: {window_frames: 5, min_score: 0.7, max_motion_mm: 10}
watchdog:
  frame_timeout_s: 2.0             # longest time without a frame while emitting
  pulse_timeout_s: 1.0
  scanner_grace_s: 2.0
  max_dropped_frames: 30          # per run; a disconnect inside the 2 s grace loses up to 20
  pose_stall_ms: 50               # longest gap in the 500 Hz pose stream
  laser_check_s: 0.5              # the laser's status is read this often while emitting
calibration: null                 # a calibration file; or pass --calibration
max_calibration_residual_mm: 1.0
