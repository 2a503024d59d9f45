# An example of the real rig: copy it, fill in the lab's addresses and ports, and measure the
# nominal probe pose (or run `hil calibrate`). Never used by the tests.
name: lab-ur5e-vantage
kind: real
nominal_probe_pose_in_base: {translation_mm: [450.0, 0.0, 100.0], rotation_deg: [180.0, 0.0, 0.0]}
workspace_box_mm: {min_mm: [350.0, -60.0, 30.0], max_mm: [550.0, 60.0, 95.0]}
tool_rotation_deg: [180.0, 0.0, 0.0]
tip_lit_length_mm: 0.0             # how far up the tool axis the laser lights its tip: 0 for a fibre's or a
                                   # needle's tip; a lit scissor tip 3 (beyond 2.1 the speed fit reads each
                                   # waveform's full window only)
robot_limits: {max_speed_mm_s: 100, max_accel_mm_s2: 1000}
laser_limits: {wavelength_nm: [690, 950], prf_hz: [10, 10]}
robot:
  host: 192.168.1.10               # the UR5e controller (RTDE on port 30004)
  frequency_hz: 500
  tcp_offset: {translation_mm: [0.0, 0.0, 185.0], rotation_deg: [0.0, 0.0, 0.0]}   # tool tip from the flange
laser:
  port: /dev/ttyUSB0
  dialect: null                    # the shipped drivers/laser/opotek_dialect.yaml: check it against the manual
trigger:
  kind: serial_box                 # or `scanner`: the laser's Q-switch sync drives the Vantage trigger input
  port: /dev/ttyACM0
scanner:
  host: 192.168.1.20               # the Vantage host running hilSendFrame.m
  port: 30100                      # hilCfg.port of hilSendFrame.m; 30100 is the default of both
deadlines:                         # seconds: how long each device may take to connect and answer first
  robot_s: 3.0                     # RTDE handshake and first data package (then `not answering`)
  trigger_s: 1.0                   # the box's reply to SYNC?
  scanner_s: 2.0                   # TCP connect to the Vantage host
  laser_s: 5.0                     # hil doctor's whole laser check (each reply: the dialect's reply_timeout_s)
